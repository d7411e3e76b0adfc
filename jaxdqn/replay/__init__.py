"""The replay: a preallocated ring of rows per seed, its samplers and prioritised sampling.

One module per job, in the order a row travels:

- ``state``: the containers (``ReplayState``, the ring of one seed; ``Rows``, rows staged on the host);
- ``ring``: ``ReplaySpec``, writing rows, and which rows can be sampled;
- ``sum_tree``: the sum tree of priorities, its updates and proportional draws;
- ``priorities``: the prioritised ring (sync of newly valid rows, TD-error refresh);
- ``samplers``: how a batch is drawn (uniform, latest, prioritized; ``register_sampler``) and the
  n-step transitions it gathers;
- ``buffer``: ``make_replay``, which assembles one ``Replay`` from a spec and a sampler.

The names below are the package's public ones (with the row flags ``RESET``, ``TERMINATED`` and
``TRUNCATED`` that ``Replay.add`` takes); a fork replaces one module's function.
"""

from jaxdqn.kernels.layout import RESET, TERMINATED, TRUNCATED
from jaxdqn.replay import sum_tree
from jaxdqn.replay.buffer import Replay, make_replay
from jaxdqn.replay.ring import ReplaySpec, pack_info
from jaxdqn.replay.samplers import Sampler, register_sampler
from jaxdqn.replay.state import ReplayState, Rows

__all__ = [
    "RESET",
    "TERMINATED",
    "TRUNCATED",
    "Replay",
    "ReplaySpec",
    "ReplayState",
    "Rows",
    "Sampler",
    "make_replay",
    "pack_info",
    "register_sampler",
    "sum_tree",
]
