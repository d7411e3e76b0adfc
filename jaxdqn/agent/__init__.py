"""The agent: a network, a learner (the loss) and an optimiser, and the one gradient step.

One module per job:

- ``networks``: the flax modules (MLP, the MinAtar and Nature CNNs, dueling, categorical and noisy
  layers) and ``make_network``;
- ``learners``: the losses (Q-learning and its double/Huber variants, C51; ``register_learner``);
- ``agent``: ``make_agent``, ``make_optimizer``, ``QFunction``, and ``update``, the step every
  learner shares;
- ``packing``: parameters as one vector of small leaves plus the large kernels whole;
- ``host_forward``: a network's forward in numpy, for acting on the host
  (``register_numpy_forward``).

The names below are the package's public ones; a fork replaces one module's function.
"""

from jaxdqn.agent.agent import Agent, QFunction, init_state, make_agent, make_optimizer, update
from jaxdqn.agent.host_forward import register_numpy_forward
from jaxdqn.agent.learners import Learner, make_learner, register_learner
from jaxdqn.agent.networks import make_network

__all__ = [
    "Agent",
    "Learner",
    "QFunction",
    "init_state",
    "make_agent",
    "make_learner",
    "make_network",
    "make_optimizer",
    "register_learner",
    "register_numpy_forward",
    "update",
]
