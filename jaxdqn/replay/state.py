"""The replay's state containers: the ring of one seed (``ReplayState``) and the rows staged on
the host between two writes (``Rows``).

NamedTuples of arrays, so ``jit``, ``vmap``, donation and orbax see plain pytrees. Shapes are
written for one seed; ``jaxdqn.core`` adds a leading seed axis ``S`` to every leaf.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxdqn.kernels.layout import CURSOR_COUNT, CURSOR_MAX_PRIORITY, CURSOR_SYNCED, INFO_ACTION, INFO_FLAGS, INFO_REWARD
from jaxdqn.replay import sum_tree


class ReplayState(NamedTuple):
    """Ring buffer of one seed: one row per env per step, stored ``[C, E, ...]``.

    A row's action, reward and flags are one ``info`` record, ``Rows.info``'s layout: one
    array instead of three, so a separate call passes fewer leaves (each costs dispatch time)
    and a sampled row's record is one cache line instead of three. ``action``, ``reward``
    and ``flags`` read it back as arrays of their own type. For the same reason the write count
    and, with prioritised replay, the count at the last priority sync and the running max
    priority (its float32 bits) share one int32 ``cursor`` (``count``, ``synced``,
    ``max_priority``).

    With prioritised replay, ``priorities`` holds one leaf per row (flat index ``slot * E + env``),
    0 for every row that cannot be sampled; uniform replay leaves the priority fields ``None``.
    The state keeps the tree's flat ``nodes`` array (``priority_nodes``) rather than the
    ``SumTree`` itself, whose flattening runs Python code on every call; ``priorities`` views it as the tree.
    """

    obs: jax.Array  # [C, E, *obs_shape] obs dtype
    info: jax.Array  # [C, E, 3] float32: action, reward, flags (TERMINATED | TRUNCATED | RESET bits)
    cursor: jax.Array  # [3] int32 (count, synced, max priority bits) with prioritised replay, else [1] (count)
    priority_nodes: Any = None  # [N] float32 nodes of the SumTree over C * E leaves, or None (uniform)

    @property
    def count(self) -> jax.Array:  # type: ignore[override]
        """``[]`` int32 rows written per env since init (the ring position is ``count % C``)."""
        return self.cursor[..., CURSOR_COUNT]

    @property
    def synced(self) -> jax.Array | None:
        """``[]`` int32 ``count`` at the last priority sync, or None (uniform)."""
        return None if self.priority_nodes is None else self.cursor[..., CURSOR_SYNCED]

    @property
    def max_priority(self) -> jax.Array | None:
        """``[]`` float32 priority given to rows as they become valid (the running max of the
        refreshed priorities, from 1), or None (uniform)."""
        if self.priority_nodes is None:
            return None
        return jax.lax.bitcast_convert_type(jnp.asarray(self.cursor)[..., CURSOR_MAX_PRIORITY], jnp.float32)

    @property
    def priorities(self) -> sum_tree.SumTree | None:
        """The sum tree of the rows' priorities ``(|td| + eps)**alpha`` (0 where not sampleable),
        over ``priority_nodes``; ``None`` for uniform replay."""
        if self.priority_nodes is None:
            return None
        return sum_tree.SumTree(self.priority_nodes, capacity=self.info.shape[-3] * self.info.shape[-2])

    @property
    def action(self) -> jax.Array:
        """``[C, E]`` int32 actions."""
        return self.info[..., INFO_ACTION].astype(jnp.int32)

    @property
    def reward(self) -> jax.Array:
        """``[C, E]`` float32 rewards."""
        return self.info[..., INFO_REWARD]

    @property
    def flags(self) -> jax.Array:
        """``[C, E]`` int32 bit fields ``TERMINATED | TRUNCATED | RESET``."""
        return self.info[..., INFO_FLAGS].astype(jnp.int32)


class Rows(NamedTuple):
    """Complete replay rows of ``F`` vector steps, staged on the host between two writes.

    Row ``f`` holds the observation acted on at that step and, packed into one float32 array
    (``jaxdqn.replay.ring.pack_info``), the action, the reward the env answered with and the flags
    (TERMINATED, TRUNCATED, and RESET for a gymnasium NEXT_STEP reset step, whose action was
    ignored). Two arrays instead of six, because every array passed into a jitted call costs
    host time (much more when it is split over two devices). Leaves are ``[F, E, ...]`` per
    seed (``[S, F, E, ...]`` in ``jaxdqn.core``).
    """

    obs: Any  # [F, E, *obs_shape] obs dtype
    info: Any  # [F, E, 3] float32: action, reward, flags (exact: small integers)
