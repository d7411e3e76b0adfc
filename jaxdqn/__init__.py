"""jaxdqn: value-based deep RL in JAX. Pure functions over explicit state pytrees; many seeds
vmapped in one process; gymnasium stepped on the host.

The API is the names in ``__all__``, importable from ``jaxdqn`` itself, by layer:

- configuration: the ``*Config`` dataclasses, ``PRESETS`` and ``get_preset`` (``jaxdqn train``),
  ``TABULAR_PRESETS`` and ``get_tabular_preset`` (``jaxdqn tabular``);
- the pure pieces, one seam each: networks (``make_network``; host acting for a module with a
  numpy forward, ``register_numpy_forward``), learners (``Learner``, ``make_learner``,
  ``register_learner``), the agent (``make_agent``, ``make_optimizer``), actors (``Actor``,
  ``epsilon_greedy``, ``make_actor``, ``register_actor``), the replay
  (``make_replay``, ``ReplaySpec``; samplers: ``Sampler``, ``register_sampler``), and the modules
  ``targets`` (TD kernels and losses), ``policy`` (action rules and schedules), ``sum_tree`` and
  ``tabular`` (Q-learning and its family over tables, value iteration); the subpackages
  ``agent`` (networks, learners, the update, the numpy forward) and ``replay`` (ring, sum tree,
  priorities, samplers), each a folder of one-job modules;
- the batched, jitted core: ``make_core``, ``Core``, ``seed_keys``, ``member_keys``;
- runs (the host layer, loaded on first use, so importing the pure core does not load
  gymnasium): ``train``, ``sweep``, ``resume``, ``TrainResult``, ``train_tabular``; reading a
  run folder back: ``load_run`` and its ``Run``.

Everything else is importable from its module (``jaxdqn.replay.ring``, ``jaxdqn.host.loop``, ...) for
forks and tests, without the promise that it keeps its name.
"""

from jaxdqn import agent, policy, replay, tabular, targets
from jaxdqn.actors import Actor, epsilon_greedy, make_actor, register_actor
from jaxdqn.agent import (
    Agent,
    Learner,
    make_agent,
    make_learner,
    make_network,
    make_optimizer,
    register_learner,
    register_numpy_forward,
)
from jaxdqn.config import (
    AgentConfig,
    EnvConfig,
    ExplorationConfig,
    LoopConfig,
    NetworkConfig,
    OptimizerConfig,
    ReplayConfig,
    TabularConfig,
    TrainConfig,
)
from jaxdqn.core import Core, make_core, member_keys, seed_keys
from jaxdqn.presets import PRESETS, TABULAR_PRESETS, get_preset, get_tabular_preset
from jaxdqn.replay import Replay, ReplaySpec, Sampler, make_replay, register_sampler, sum_tree

HOST_NAMES = ("train", "sweep", "resume", "TrainResult")
RUN_NAMES = ("load_run", "Run")


def __getattr__(name: str):
    """``train``, ``sweep``, ``resume``, ``TrainResult``, ``train_tabular``, ``load_run`` and
    ``Run`` load the host layer (gymnasium) on first use, so importing the pure core does not."""
    if name in HOST_NAMES:
        from jaxdqn.host import training

        return getattr(training, name)
    if name in RUN_NAMES:
        from jaxdqn.host import runs

        return getattr(runs, name)
    if name == "train_tabular":
        from jaxdqn.host import tabular as host_tabular

        return host_tabular.train_tabular
    raise AttributeError(f"module 'jaxdqn' has no attribute {name!r}")


__all__ = [
    "PRESETS",
    "TABULAR_PRESETS",
    "Actor",
    "Agent",
    "AgentConfig",
    "Core",
    "EnvConfig",
    "ExplorationConfig",
    "Learner",
    "LoopConfig",
    "NetworkConfig",
    "OptimizerConfig",
    "Replay",
    "ReplayConfig",
    "ReplaySpec",
    "Run",
    "Sampler",
    "TabularConfig",
    "TrainConfig",
    "TrainResult",
    "agent",
    "epsilon_greedy",
    "get_preset",
    "get_tabular_preset",
    "load_run",
    "make_actor",
    "make_agent",
    "make_core",
    "make_learner",
    "make_network",
    "make_optimizer",
    "make_replay",
    "member_keys",
    "policy",
    "register_actor",
    "register_learner",
    "register_numpy_forward",
    "register_sampler",
    "replay",
    "resume",
    "seed_keys",
    "sum_tree",
    "sweep",
    "tabular",
    "targets",
    "train",
    "train_tabular",
]
