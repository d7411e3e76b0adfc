"""The priorities of a prioritised replay (Schaul et al. 2016): one sum-tree leaf per row of the
ring (``jaxdqn.replay.ring``), ``p_i = (|priority_i| + eps)**alpha`` from the learner's priorities
(``|td|`` for Q-learning), 0 wherever a row cannot start a transition.

``extend`` leaves the tree alone: ``sync`` (once per update, in ``train_step``) gives the rows
added since the last sync the running max priority (0 for RESET rows and the newest row),
because tree work inside the per-step call costs XLA:CPU's latency for every dependent kernel on
every step, against once per update. ``update_priorities`` ignores non-finite priorities and rows
whose leaf is 0 (a row that the ring overwrote with a valid one since it was drawn, one update
ago, takes the priority of the row it replaced: rare, and harmless beyond one stale priority).

On CPU, ``update_priorities`` and the windowed ``sync`` each run as one kernel call
(``jaxdqn.kernels.replay``) unless ``spec.kernels`` is off; the jnp programs here are their
definition. Every function takes the ``ReplaySpec`` first.
"""

from __future__ import annotations

from typing import cast

import jax
import jax.numpy as jnp

from jaxdqn.kernels import dispatch
from jaxdqn.kernels.layout import CURSOR_MAX_PRIORITY, CURSOR_SYNCED
from jaxdqn.replay import ring, sum_tree
from jaxdqn.replay.ring import ReplaySpec
from jaxdqn.replay.state import ReplayState


def tree_of(state: ReplayState) -> sum_tree.SumTree:
    """The sum tree (a prioritised replay's state has it, and ``synced`` and ``max_priority``;
    only a uniform one's are ``None``)."""
    return cast(sum_tree.SumTree, state.priorities)


def last_sync(state: ReplayState) -> jax.Array:
    return cast(jax.Array, state.synced)


def running_max(state: ReplayState) -> jax.Array:
    return cast(jax.Array, state.max_priority)


def sync_fits(spec: ReplaySpec, state: ReplayState):
    """``[]`` bool: the rows added since the last sync fit the windowed path of ``sync``."""
    return state.count - last_sync(state) + 1 <= spec.sync_rows


def unsynced(spec: ReplaySpec, state: ReplayState):
    """``(first, changed, wrapped)``: the ring position of the first row whose validity changed
    since the last sync (the row before the first new one), how many rows per env from there,
    and whether the ring has wrapped (then the ``K - 1`` oldest rows per env are not
    sampleable)."""
    return last_sync(state) - 1, state.count - last_sync(state) + 1, state.count > spec.capacity


def windowed_sync(spec: ReplaySpec, state: ReplayState, tree: sum_tree.SumTree) -> sum_tree.SumTree:
    """``sync`` as one ``sum_tree.set`` of ``(sync_every + 1) * E`` leaves (plus, once wrapped,
    the ``K - 1`` oldest rows per env with frame stacking), valid while ``sync_fits``."""
    num_envs, history = spec.num_envs, spec.history
    first, changed, wrapped = unsynced(spec, state)
    envs = jnp.arange(num_envs)[None, :]
    new_rows = first + jnp.arange(spec.sync_rows)  # the window never wraps onto itself
    slots = (jnp.concatenate([new_rows, state.count + jnp.arange(history)]) % spec.capacity)[:, None]
    unchanged = jnp.concatenate([jnp.arange(spec.sync_rows) >= changed, jnp.full(history, ~wrapped)])[:, None]
    index = jnp.where(unchanged, -1, slots * num_envs + envs).ravel()  # -1: skipped

    def in_jnp(tree, index):
        slot, env = index // num_envs, index % num_envs
        fresh = jnp.where(ring.row_valid(spec, state, slot, env), running_max(state), 0.0)
        return sum_tree.set(tree, index, fresh)

    def in_kernel(tree, index):
        from jaxdqn.kernels.replay import sync_priorities

        nodes = sync_priorities(tree, state.info, state.cursor, index, history)
        return tree.replace(nodes=nodes)

    return dispatch.kernel_or_definition(in_kernel, in_jnp, tree, index, use_kernel=spec.kernels)


def rebuilt_sync(spec: ReplaySpec, state: ReplayState, tree: sum_tree.SumTree) -> sum_tree.SumTree:
    """``sync`` by rebuilding the tree from all its leaves in ``O(capacity)`` (the first sync
    after the warm-up, or any longer gap)."""
    capacity, history = spec.capacity, spec.history
    first, changed, wrapped = unsynced(spec, state)
    slots = jnp.arange(capacity)
    in_range = ((slots - first) % capacity < changed) | (changed >= capacity)
    in_range = in_range | (wrapped & (ring.age(spec, state, slots) < history))
    current = sum_tree.get(tree, jnp.arange(spec.num_rows)).reshape(capacity, spec.num_envs)
    fresh = jnp.where(ring.valid_mask(spec, state), running_max(state), 0.0)
    return sum_tree.rebuild(tree, jnp.where(in_range[:, None], fresh, current).ravel())


def sync(spec: ReplaySpec, state: ReplayState, whole=None) -> ReplayState:
    """Bring the priorities up to date with the rows added since the last sync.

    Rows ``synced - 1 .. count - 1`` (ring positions) are the ones whose validity changed: the
    row before the first new one gained its successor, and the new ones were written; with frame
    stacking, so did the ``K - 1`` oldest rows once the ring has wrapped. Each gets the running
    max priority if it is valid, else 0. ``whole=False``: ``windowed_sync`` (valid while
    ``sync_fits``); ``whole=True``: ``rebuilt_sync``; ``None`` picks per state with ``lax.cond``
    (under ``vmap`` a batched ``cond`` runs both, so ``core`` picks once for all seeds).
    """
    if whole is None:
        tree = jax.lax.cond(
            sync_fits(spec, state),
            lambda t: windowed_sync(spec, state, t),
            lambda t: rebuilt_sync(spec, state, t),
            tree_of(state),
        )
    else:
        tree = (rebuilt_sync if whole else windowed_sync)(spec, state, tree_of(state))
    return state._replace(priority_nodes=tree.nodes, cursor=state.cursor.at[..., CURSOR_SYNCED].set(state.count))


def update_priorities(spec: ReplaySpec, state: ReplayState, index, td, alpha=None) -> ReplayState:
    """Leaves ``index [K]`` <- ``(|td| + eps)**alpha``, except for non-finite ``td [K]`` and rows
    whose leaf is 0 (not sampleable as of the last ``sync``); the running max follows. ``alpha``
    defaults to the spec's. On CPU one kernel call unless ``spec.kernels`` is off.

    Validity is read from the tree itself (once synced, a leaf is positive exactly on valid rows):
    the refresh then touches only the leaves' cache lines, not the flags' too. ``train_step``
    syncs first, so there that is exactly the rows sampleable now; a row whose validity changed
    since the last sync is one that the next sync sets anew.
    """
    alpha = spec.alpha if alpha is None else alpha
    operands = (state, jnp.asarray(index, jnp.int32), jnp.asarray(td, jnp.float32), jnp.asarray(alpha, jnp.float32))
    nodes, cursor = dispatch.kernel_or_definition(
        lambda *ops: refresh_kernel(spec, *ops),
        lambda *ops: refresh_jnp(spec, *ops),
        *operands,
        use_kernel=spec.kernels,
    )
    return state._replace(priority_nodes=nodes, cursor=cursor)


def refresh_jnp(spec: ReplaySpec, state: ReplayState, index, td, alpha):
    """``update_priorities``'s new ``(nodes, cursor)`` in jnp."""
    fresh = (jnp.abs(td) + spec.priority_eps) ** alpha
    in_range = (index >= 0) & (index < spec.num_rows)
    current = sum_tree.get(tree_of(state), jnp.where(in_range, index, 0))
    usable = jnp.isfinite(fresh) & in_range & (current > 0)
    tree = sum_tree.set(tree_of(state), jnp.where(usable, index, -1), fresh)
    largest = jnp.maximum(running_max(state), jnp.max(jnp.where(usable, fresh, 0.0)))
    return tree.nodes, state.cursor.at[..., CURSOR_MAX_PRIORITY].set(ring.float_bits(largest))


def refresh_kernel(spec: ReplaySpec, state: ReplayState, index, td, alpha):
    """``refresh_jnp`` as one CPU kernel call."""
    from jaxdqn.kernels.replay import refresh_priorities

    return refresh_priorities(tree_of(state), state.cursor, index, td, alpha, spec.priority_eps)
