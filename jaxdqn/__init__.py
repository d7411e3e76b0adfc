"""jaxdqn: value-based deep RL in JAX. Pure functions over explicit state pytrees; many seeds
vmapped in one process; gymnasium stepped on the host."""

from jaxdqn import sum_tree
from jaxdqn.agent import Agent, make_agent, make_optimizer
from jaxdqn.config import (
    AgentConfig,
    ExplorationConfig,
    LoopConfig,
    NetworkConfig,
    OptimizerConfig,
    ReplayConfig,
    TrainConfig,
)
from jaxdqn.core import Core, make_core, member_keys, seed_keys
from jaxdqn.networks import make_network
from jaxdqn.presets import PRESETS, get_preset
from jaxdqn.replay import Replay, make_replay


def __getattr__(name: str):
    """``train``, ``sweep``, ``resume`` and ``TrainResult`` load the host layer (gymnasium) on first use, so
    importing the pure core does not."""
    if name in ("train", "sweep", "resume", "TrainResult"):
        from jaxdqn.host import training

        return getattr(training, name)
    raise AttributeError(f"module 'jaxdqn' has no attribute {name!r}")


__all__ = [
    "PRESETS",
    "Agent",
    "AgentConfig",
    "Core",
    "ExplorationConfig",
    "LoopConfig",
    "NetworkConfig",
    "OptimizerConfig",
    "Replay",
    "ReplayConfig",
    "TrainConfig",
    "TrainResult",
    "get_preset",
    "make_agent",
    "make_core",
    "make_network",
    "make_optimizer",
    "make_replay",
    "member_keys",
    "resume",
    "seed_keys",
    "sum_tree",
    "sweep",
    "train",
]
