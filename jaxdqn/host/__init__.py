"""The host side of jaxdqn: gymnasium envs stepped outside ``jit``, the training loop, runs and
their output folders, checkpoints, multi-host runs, metrics, evaluation, sweeps and plots.

It drives the pure core (the modules at the top of ``jaxdqn``) and is the only layer that imports
gymnasium, orbax, matplotlib or touches files; nothing in the core imports it.
"""
