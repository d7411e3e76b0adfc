"""Paths into a member's state: how a sweep's values reach the leaves of the pieces that own them.

Each piece keeps its own sweepable hyperparameters in its state (the optimiser's injected
learning rate, the agent's target period, the learner's values, the replay's discount, the
actor's schedule), so the per-member values of a sweep are writes of leaves: a path is a tuple
of names, each a ``NamedTuple`` field or a ``dict`` key, from the root of a ``TrainState`` to a
``[]`` leaf (``("agent", "opt_state", "hyperparams", "learning_rate")``). ``write`` is the one
mechanism; which config field goes to which path is the edge's business
(``jaxdqn.host.training.STATE_PATHS``), so a piece with a new hyperparameter adds a leaf and
nothing else learns of it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

Path = tuple[str, ...]


def leaves(values: Mapping[str, float]) -> dict:
    """A piece's declared hyperparameters (name -> built value) as the ``[]`` float32 leaves of
    a member's state that a sweep writes."""
    return {name: jnp.asarray(value, jnp.float32) for name, value in values.items()}


def dotted(path: Path) -> str:
    """``("agent", "hyper", "tau")`` -> ``"agent.hyper.tau"``."""
    return ".".join(path)


def children(node) -> list[str]:
    """The names one step below ``node``: a NamedTuple's fields or a dict's keys (else none)."""
    if isinstance(node, Mapping):
        return [str(name) for name in node]
    return list(getattr(node, "_fields", ()))


def read(tree, path: Path) -> Any:
    """The leaf of ``tree`` at ``path``; a ``ValueError`` naming the path where it is missing."""
    node = tree
    for depth, name in enumerate(path):
        if name not in children(node):
            raise ValueError(
                f"{dotted(path)}: {dotted(path[:depth]) or 'the state'} has no {name!r} "
                f"(it has {', '.join(children(node)) or 'nothing'})"
            )
        node = node[name] if isinstance(node, Mapping) else getattr(node, name)
    return node


def write(tree, values: Mapping[Path, Any]):
    """``tree`` with the leaf at each path of ``values`` replaced by its value (a new tree; dicts
    and NamedTuples along the way are copied, nothing else). Every path must exist (``read``'s
    ``ValueError`` otherwise), so a value never lands beside the leaf it was meant for."""
    for path, value in values.items():
        read(tree, path)
        tree = replaced(tree, path, value)
    return tree


def replaced(node, path: Path, value):
    if not path:
        return value
    name, rest = path[0], path[1:]
    if isinstance(node, Mapping):
        return {**node, name: replaced(node[name], rest, value)}
    return node._replace(**{name: replaced(getattr(node, name), rest, value)})
