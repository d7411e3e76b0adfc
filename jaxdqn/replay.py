"""Preallocated ring replay with n-step returns assembled at sample time.

Layout: one row per env per step, stored ``[C, E, ...]`` per seed (``[S, C, E, ...]`` once
``core`` vmaps it). A row holds the observation the action was taken in and one info record of
the action, the reward and flags that followed, and a RESET bit for a gymnasium NEXT_STEP reset
step (its action was ignored: never a transition); the record is ``Rows.info``'s, so a write is
one scatter for the observations and one for the records. The successor of row ``t`` is row
``t + 1`` of the same env, so each observation is stored once; at an episode end that next row is
the reset row, whose observation is the true final observation, which is what a truncation
bootstraps from.

n-step handling: windows are built when sampling, from 1-step rows, so ``n`` can change without
refilling and the same path serves uniform and prioritised sampling. A window from row
``i`` runs at most ``n`` steps, stops after a terminated (discount 0) or truncated (bootstrap from
the next row) row, and never reaches past the newest written row, so it cannot cross the cursor.
It also stops before a RESET row, bootstrapping from its observation (the true successor): a
RESET row normally follows an episode end anyway, but a run resumed without env state marks the
step it lost RESET in the middle of an episode (see ``jaxdqn.host.training``).
Uniform sampling: each draw takes the first valid row among 4 candidates drawn uniformly over
the written rows that have a successor, which is exactly uniform over valid rows, in O(B) work
whatever the capacity (a prefix sum over the valid mask would cost O(capacity)). If all 4
candidates are invalid (RESET rows, or with stacked frames rows whose history was overwritten:
probability p**4 for a share p of such rows, below 1e-4 for episodes of 10 steps or more), the
draw gets ``weight = 0`` and adds nothing to the loss. Four rather than eight, because the
candidates' random bits (XLA:CPU runs threefry as a rolled loop) are a noticeable part of a
small update.

Prioritised sampling (Schaul et al. 2016) keeps one sum-tree leaf per row, ``P(i) = p_i / sum p``
with ``p_i = (|delta_i| + eps)**alpha``. A leaf is positive exactly while its row is valid, so the
tree itself is the valid mask and sampling never sees a row without a successor. ``add`` leaves
the tree alone: ``sync`` (once per update, in ``train_step``) gives the rows added since the last
sync the running max priority (0 for RESET rows and the newest row), because tree work inside the
per-step call costs XLA:CPU's latency for every dependent kernel on every step, against once
per update. Importance weights are ``(N * P(i))**-beta`` over the ``N`` valid rows, divided by the
batch's largest (computed as ``(p_i / min_j p_j)**-beta``, the same number with ``N`` cancelled);
``update_priorities`` ignores non-finite TD errors and rows whose leaf is 0 (a row that the ring
overwrote with a valid one since it was drawn, one update ago, takes the error of the row it
replaced: rare, and harmless beyond one stale priority).

CPU kernels: on CPU the transitions of a sample (n-step windows, importance weights, both
observations; with prioritised sampling the sum tree's stratified draw too),
``update_priorities`` and the windowed ``sync`` each run as one kernel call
(``jaxdqn.kernels.replay``), because XLA:CPU pays a fixed latency per dependent kernel and the
jnp programs chain about a dozen (and it splits a small fusion that reads a large buffer into
thread-pool tasks, a fork-join each). The
jnp programs stay the definition: they run on every other platform and with ``kernels=False``,
and the tests hold the kernels to them. Frame-stacked buffers sample in jnp.

Frame stacking (``frame_stack=K > 1``, pixel envs whose observation is ``[H, W, K]``, the last
``K`` frames channels-last): a row stores only its newest frame ``obs[..., -1]``, so each frame is
stored once instead of ``2K`` times (``K`` stack slots, again as the next observation), and the
stack of a row is rebuilt at sample time from the rows before it of the same env. The previous
``K - 1`` frames come from the rows before, up to the episode start (the row after a RESET row,
or the first row written); older slots repeat the episode's first frame, which is what
``gymnasium.wrappers.FrameStackObservation`` (padding ``"reset"``) gives. Once the ring has
wrapped, the ``K - 1`` oldest rows of each env may miss frames that were overwritten, so they
are not sampleable (``(K - 1) / capacity`` of the rows).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn import sum_tree
from jaxdqn.kernels import dispatch
from jaxdqn.kernels.layout import RESET, TERMINATED, TRUNCATED
from jaxdqn.types import (
    CURSOR_COUNT,
    CURSOR_MAX_PRIORITY,
    CURSOR_SYNCED,
    INFO_ACTION,
    INFO_FLAGS,
    INFO_REWARD,
    Batch,
    ReplayState,
    Rows,
)

CANDIDATES = 4  # candidates per draw; all 4 are invalid with probability p**4


def pack_info(action, reward, terminated, truncated, reset, xp=np):
    """``Rows.info [..., 3]`` float32 from ``[...]`` arrays: the action, the reward and the flag
    bits ``TERMINATED | TRUNCATED | RESET`` (whole numbers below 2**24, so exact in float32), in
    the order of ``jaxdqn.types``' ``INFO_ACTION``, ``INFO_REWARD``, ``INFO_FLAGS``.
    ``xp``: ``numpy`` on the host (the loop's stage), ``jax.numpy`` in jitted code."""
    flags = (
        xp.asarray(terminated).astype(xp.int32) * TERMINATED
        + xp.asarray(truncated).astype(xp.int32) * TRUNCATED
        + xp.asarray(reset).astype(xp.int32) * RESET
    )
    return xp.stack([xp.asarray(action), xp.asarray(reward), flags], axis=-1).astype(xp.float32)


def float_bits(value) -> jax.Array:
    """The int32 bits of the float32 ``value``: how ``ReplayState.cursor`` holds the running max
    priority (one int32 leaf for the counts and the max instead of two leaves)."""
    return jax.lax.bitcast_convert_type(jnp.asarray(value, jnp.float32), jnp.int32)


def importance_weights(priority, beta):
    """``[B]`` importance weights of draws made with probabilities ``P(i) = p_i / sum_j p_j``
    from their priorities ``p = priority [B]``: ``(N * P(i))**-beta / max_k (N * P(k))**-beta``,
    computed as ``(p_i / min_k p_k)**-beta`` (``N`` and the total cancel, so no pass over the
    buffer counts its rows); draws of priority 0 (no valid row) get weight 0. Uniform draws are
    ``p = 1`` on valid rows with ``beta = 0``: weight 1.
    """
    smallest = jnp.min(jnp.where(priority > 0, priority, jnp.inf))
    return jnp.where(priority > 0, (priority / smallest) ** -beta, 0.0)


class Replay(NamedTuple):
    """Pure functions of one seed's replay buffer.

    - ``init(example_obs [*obs_shape]) -> ReplayState`` (with ``frame_stack=K > 1`` the storage
      holds one frame per row, ``[C, E, *obs_shape[:-1]]``)
    - ``extend(state, rows: Rows [F, E, ...], num_rows) -> state``: write the first ``num_rows``
      staged steps (one program for every count)
    - ``add(state, obs [E, ...], action [E], reward [E], terminated [E], truncated [E], reset [E])``:
      one step
    - ``mark_newest_reset(state) -> state``: the newest row of each env becomes a RESET row
    - ``sample(state, key, batch_size, beta=1.0, gamma=None) -> Batch`` (``batch_size`` is
      static; ``beta`` is the importance exponent of prioritised sampling; ``gamma`` may be
      traced, default: the one the replay was built with)
    - ``sync(state, whole=None) -> state``: prioritised only (else ``None``); gives the rows
      added since the last sync their priorities (prioritised sampling sees the rows as of the
      last sync); ``sync_fits(state) -> [] bool`` whether ``whole=False`` suffices
    - ``update_priorities(state, index [K], td [K], alpha=None) -> state`` (prioritised only,
      else ``None``)
    - ``valid_mask(state) -> [C, E] bool`` rows that can start a transition
    - ``prioritized``: whether sampling follows the priorities
    """

    init: Callable
    extend: Callable
    add: Callable
    mark_newest_reset: Callable
    sample: Callable
    sync: Callable | None
    sync_fits: Callable | None
    update_priorities: Callable | None
    valid_mask: Callable
    prioritized: bool


def make_replay(
    *,
    capacity: int,
    num_envs: int,
    n_step: int = 1,
    gamma: float = 0.99,
    prioritized: bool = False,
    alpha: float = 0.6,
    priority_eps: float = 1e-6,
    sync_every: int = 1,
    frame_stack: int = 1,
    kernels: bool = True,
) -> Replay:
    """Ring buffer of ``capacity`` rows for each of ``num_envs`` envs, n-step at sample time,
    sampled uniformly or, with ``prioritized``, by priority ``(|td| + priority_eps)**alpha``.

    ``sync_every``: the rows per env usually added between two ``sync`` calls (the training
    period in vector steps); longer gaps are handled exactly, by a slower path.
    ``frame_stack``: ``K > 1`` for observations ``[..., K]`` that stack the last ``K`` frames on
    their last axis; each row then stores its newest frame only (see the module docstring).
    ``kernels``: on CPU, run the assembly of sampled transitions and the priority update as one
    kernel call each (``jaxdqn.kernels.replay``); ``False`` runs the jnp programs every other
    platform runs.
    """
    if n_step >= capacity:
        raise ValueError(f"n_step={n_step} must be smaller than capacity={capacity}.")
    if not isinstance(frame_stack, int) or isinstance(frame_stack, bool) or not 1 <= frame_stack < capacity:
        raise ValueError(f"frame_stack={frame_stack!r} must be an int in [1, capacity={capacity}).")
    num_rows = capacity * num_envs
    default_gamma, default_alpha = gamma, alpha
    sync_rows = min(sync_every + 1, capacity)  # rows per env a windowed sync recomputes

    history = frame_stack - 1  # earlier rows a row's stack reads

    def kernel_or_jnp(kernel, definition, *operands, supported: bool = True):
        """``kernel(*operands)`` (a ``jaxdqn.kernels.replay`` call) on CPU when ``kernels`` is on,
        the kernel ``supported`` this case and the CPU kernels can run
        (``dispatch.kernel_or_definition``), else ``definition(*operands)``, the jnp program
        every other platform runs."""
        if not (kernels and supported):
            return definition(*operands)
        return dispatch.kernel_or_definition(kernel, definition, *operands)

    def init(example_obs) -> ReplayState:
        example_obs = jnp.asarray(example_obs)
        if history and (example_obs.ndim == 0 or example_obs.shape[-1] != frame_stack):
            raise ValueError(
                f"frame_stack={frame_stack} needs observations whose last axis stacks {frame_stack} frames; "
                f"got shape {example_obs.shape}."
            )
        frame_shape = example_obs.shape[:-1] if history else example_obs.shape
        return ReplayState(
            obs=jnp.zeros((capacity, num_envs, *frame_shape), example_obs.dtype),
            info=jnp.zeros((capacity, num_envs, 3), jnp.float32),
            cursor=jnp.stack([0, 0, float_bits(1.0)]) if prioritized else jnp.zeros((1,), jnp.int32),  # CURSOR_*
            priority_nodes=sum_tree.init(num_rows).nodes if prioritized else None,
        )

    def extend(state: ReplayState, rows: Rows, num_rows) -> ReplayState:
        """Write the first ``num_rows`` (may be traced) of ``rows [F, E, ...]`` after the newest
        row, one scatter for the observations and one for the info records; rows ``f >=
        num_rows`` aim past the ring and are dropped, so one program serves every count. Needs
        ``F <= capacity``."""
        num_staged = rows.info.shape[0]
        if num_staged > capacity:
            raise ValueError(f"rows of {num_staged} steps cannot be written at once into capacity={capacity}.")
        f = jnp.arange(num_staged)
        slots = jnp.where(f < num_rows, (state.count + f) % capacity, capacity)
        frames = rows.obs[..., -1] if history else rows.obs
        return state._replace(
            obs=state.obs.at[slots].set(frames.astype(state.obs.dtype), mode="drop"),
            info=state.info.at[slots].set(rows.info.astype(jnp.float32), mode="drop"),
            cursor=state.cursor.at[..., CURSOR_COUNT].add(jnp.asarray(num_rows, jnp.int32)),
        )

    def add(state: ReplayState, obs, action, reward, terminated, truncated, reset) -> ReplayState:
        """One row per env (``[E, ...]`` each): ``extend`` with a single step."""
        info = pack_info(action, reward, terminated, truncated, reset, xp=jnp)
        return extend(state, Rows(jnp.asarray(obs)[None], info[None]), 1)

    def mark_newest_reset(state: ReplayState) -> ReplayState:
        """Make the newest row of every env a RESET row (no transition starts there, and windows
        stop before it): for a step whose successor was lost (envs restarted on resume)."""
        newest = (state.count - 1) % capacity
        flags = row_flags(state, newest, jnp.arange(num_envs)) | RESET
        marked = state.info.at[newest, :, INFO_FLAGS].set(flags.astype(jnp.float32))
        return state._replace(info=jnp.where(state.count > 0, marked, state.info))

    # a prioritised replay's state has all of these (the properties are None only when uniform)
    def tree_of(state: ReplayState) -> sum_tree.SumTree:
        return cast(sum_tree.SumTree, state.priorities)

    def last_sync(state: ReplayState) -> jax.Array:
        return cast(jax.Array, state.synced)

    def running_max(state: ReplayState) -> jax.Array:
        return cast(jax.Array, state.max_priority)

    def row_flags(state: ReplayState, slot, env):
        """The flag bits (int32) of rows ``(slot, env)`` (broadcast together), gathered from their
        info records."""
        return state.info[slot, env, INFO_FLAGS].astype(jnp.int32)

    def successors(state: ReplayState, slot):
        """Rows written after each slot in ``slot`` (its ring distance to the newest row)."""
        return ((state.count - 1) % capacity - slot) % capacity

    def age(state: ReplayState, slot):
        """Rows written before each slot that are still stored (its ring distance to the oldest)."""
        return jnp.where(state.count > capacity, (slot - state.count) % capacity, slot)

    def row_valid(state: ReplayState, slot, env):
        """Whether rows ``(slot, env)`` (broadcast together) can start a transition: written,
        with a successor written after them, not a RESET row and, with frame stacking, with the
        rows its stack may read still stored."""
        written = slot < jnp.minimum(state.count, capacity)
        valid = written & (successors(state, slot) >= 1) & ((row_flags(state, slot, env) & RESET) == 0)
        if history:
            valid = valid & ((state.count <= capacity) | (age(state, slot) >= history))
        return valid

    def stacked(state: ReplayState, slot, env):
        """Observations of rows ``(slot [N], env [N])``: the stored rows or, with frame stacking,
        their stacks ``[N, ..., K]`` rebuilt from the frames of the rows of the same episode
        before them (the earliest one repeated where the episode is younger than ``K``)."""
        if not history:
            return state.obs[slot, env]
        # depth: the earlier rows of the same episode, up to K - 1, still stored
        depth, same_episode = jnp.zeros_like(slot), jnp.ones(slot.shape, bool)
        stored = age(state, slot)
        for back in range(1, frame_stack):
            earlier = (slot - back) % capacity
            same_episode = same_episode & (back <= stored) & ((row_flags(state, earlier, env) & RESET) == 0)
            depth = depth + same_episode
        offsets = jnp.minimum(jnp.arange(history, -1, -1)[None, :], depth[:, None])  # [N, K], oldest first
        frames = state.obs[(slot[:, None] - offsets) % capacity, env[:, None]]  # [N, K, ...]
        return jnp.moveaxis(frames, 1, -1)

    def valid_mask(state: ReplayState):
        return row_valid(state, jnp.arange(capacity)[:, None], jnp.arange(num_envs)[None, :])

    def window_jnp(state: ReplayState, rows, priority, beta, gamma):
        """``(obs_tm1, a_tm1, r_t, discount_t, obs_t, weight)`` of the n-step windows that start
        at buffer rows ``rows [B]`` (``slot * E + env``), drawn with probabilities proportional
        to ``priority [B]`` (``importance_weights``).

        ``G = sum_j alive_j * prod_{k<j} d_k * r_j`` and ``Gamma = prod_{alive k} d_k`` with
        ``d_k = gamma * (1 - terminated_k)``, where step ``j`` is alive if it has been written
        (``j < successors``), is not a RESET row and no earlier step of the window ended its episode; the target
        bootstraps from the row after the last alive step. The loop over the ``n`` columns is
        unrolled into elementwise work that XLA fuses into one kernel (a scan or cumsum over
        ``n`` costs a kernel each).
        """
        slot, env = rows // num_envs, rows % num_envs
        available = successors(state, slot)  # rows written after each start row
        steps = (slot[:, None] + jnp.arange(n_step)) % capacity  # [B, n] the window's rows
        records = state.info[steps, env[:, None]]  # [B, n, 3]
        flags, rewards = records[..., INFO_FLAGS].astype(jnp.int32), records[..., INFO_REWARD]
        ret, discount = jnp.zeros(slot.shape, jnp.float32), jnp.ones(slot.shape, jnp.float32)
        alive, length = jnp.ones(slot.shape, bool), jnp.zeros_like(slot)
        for j in range(n_step):
            alive = alive & (j < available) & ((flags[:, j] & RESET) == 0)
            ret = ret + jnp.where(alive, discount * rewards[:, j], 0.0)
            length = length + alive
            terminated = (flags[:, j] & TERMINATED) != 0
            discount = jnp.where(alive, discount * gamma * (1.0 - terminated), discount)
            alive = alive & ((flags[:, j] & (TERMINATED | TRUNCATED)) == 0)
        ends = jnp.concatenate([slot, (slot + length) % capacity])  # one gather for both ends
        obs = stacked(state, ends, jnp.concatenate([env, env]))
        batch_size = slot.shape[0]
        weight = importance_weights(priority, beta)
        action = state.info[slot, env, INFO_ACTION].astype(jnp.int32)
        return obs[:batch_size], action, ret, discount, obs[batch_size:], weight

    def window_kernel(state: ReplayState, rows, priority, beta, gamma):
        """``window_jnp`` as one CPU kernel call (``jaxdqn.kernels.replay``)."""
        from jaxdqn.kernels.replay import n_step_transitions

        return n_step_transitions(state.obs, state.info, state.cursor, rows, priority, beta, gamma, n_step)

    def transitions(state: ReplayState, rows, priority, beta, gamma) -> Batch:
        """The n-step transitions that start at buffer rows ``rows [B]`` (``window_jnp``), on CPU
        as one kernel call unless frames are stacked or ``kernels`` is off."""
        rows, priority = rows.astype(jnp.int32), priority.astype(jnp.float32)
        beta, gamma = jnp.asarray(beta, jnp.float32), jnp.asarray(gamma, jnp.float32)
        window = kernel_or_jnp(window_kernel, window_jnp, state, rows, priority, beta, gamma, supported=not history)
        obs_tm1, a_tm1, r_t, discount_t, obs_t, weight = window
        return Batch(obs_tm1, a_tm1, r_t, discount_t, obs_t, index=rows, weight=weight)

    def sample_uniform(state: ReplayState, key, batch_size: int, gamma) -> Batch:
        size = jnp.minimum(state.count, capacity)
        oldest = jnp.where(state.count > capacity, state.count % capacity, 0)
        # Candidates are uniform over the (size - 1) * E rows that have a successor; the first
        # valid one (not a RESET row, nor one whose frames were overwritten) is the draw.
        candidates = jax.random.randint(key, (batch_size, CANDIDATES), 0, jnp.maximum(size - 1, 1) * num_envs)
        slots, envs = (oldest + candidates // num_envs) % capacity, candidates % num_envs
        ok = row_valid(state, slots, envs)
        first = jnp.argmax(ok, axis=1)
        pick = jnp.arange(batch_size)
        rows = slots[pick, first] * num_envs + envs[pick, first]
        return transitions(state, rows, ok[pick, first], 0.0, gamma)  # weight 1 if valid, else 0

    def sample_prioritized(state: ReplayState, key, batch_size: int, beta, gamma) -> Batch:
        """Rows drawn stratified from the sum tree, then their transitions; on CPU (threefry
        keys, no frame stacking) both in one kernel call (``replay_kernels.prioritized_transitions``)."""
        key = sum_tree.typed_key(key)
        beta, gamma = jnp.asarray(beta, jnp.float32), jnp.asarray(gamma, jnp.float32)

        def draw_then_assemble(state, key, beta, gamma):
            index, priority = sum_tree.sample_with_priorities(tree_of(state), key, batch_size)
            return transitions(state, index, priority, beta, gamma)

        def in_one_kernel(state, key, beta, gamma):
            from jaxdqn.kernels.replay import prioritized_transitions

            storage = (state.obs, state.info, state.cursor, tree_of(state))
            obs_tm1, a_tm1, r_t, discount_t, obs_t, index, weight = prioritized_transitions(
                *storage, jax.random.key_data(key), beta, gamma, n_step, batch_size
            )
            return Batch(obs_tm1, a_tm1, r_t, discount_t, obs_t, index=index, weight=weight)

        supported = not history and sum_tree.kernels_draw(key)
        return kernel_or_jnp(in_one_kernel, draw_then_assemble, state, key, beta, gamma, supported=supported)

    def sample(state: ReplayState, key, batch_size: int, beta=1.0, gamma=None) -> Batch:
        gamma = default_gamma if gamma is None else gamma
        if prioritized:
            return sample_prioritized(state, key, batch_size, beta, gamma)
        return sample_uniform(state, key, batch_size, gamma)

    def sync_fits(state: ReplayState):
        """``[]`` bool: the rows added since the last sync fit the windowed path of ``sync``."""
        return state.count - last_sync(state) + 1 <= sync_rows

    def sync(state: ReplayState, whole=None) -> ReplayState:
        """Bring the priorities up to date with the rows added since the last sync.

        Rows ``synced - 1 .. count - 1`` (ring positions) are the ones whose validity changed:
        the row before the first new one gained its successor, and the new ones were written;
        with frame stacking, so did the ``K - 1`` oldest rows once the ring has wrapped.
        Each gets the running max priority if it is valid, else 0. With ``whole=False`` (valid
        while ``sync_fits``) that is one ``sum_tree.set`` of ``(sync_every + 1) * E`` leaves;
        ``whole=True`` rebuilds the tree from all its leaves in ``O(capacity)`` (the first sync
        after the warm-up); ``None`` picks per state with ``lax.cond`` (under ``vmap`` a batched
        ``cond`` runs both, so ``core`` picks once for all seeds).
        """
        changed = state.count - last_sync(state) + 1  # rows per env to recompute
        first = last_sync(state) - 1
        envs = jnp.arange(num_envs)[None, :]

        wrapped = state.count > capacity  # then the `history` oldest rows per env are not sampleable

        def windowed(tree):
            new_rows = first + jnp.arange(sync_rows)  # the window never wraps onto itself
            slots = (jnp.concatenate([new_rows, state.count + jnp.arange(history)]) % capacity)[:, None]
            unchanged = jnp.concatenate([jnp.arange(sync_rows) >= changed, jnp.full(history, ~wrapped)])[:, None]
            index = jnp.where(unchanged, -1, slots * num_envs + envs).ravel()  # -1: skipped

            def in_jnp(tree, index):
                slot, env = index // num_envs, index % num_envs
                fresh = jnp.where(row_valid(state, slot, env), running_max(state), 0.0)
                return sum_tree.set(tree, index, fresh)

            def in_kernel(tree, index):
                from jaxdqn.kernels.replay import sync_priorities

                nodes = sync_priorities(tree, state.info, state.cursor, index, history)
                return tree.replace(nodes=nodes)

            return kernel_or_jnp(in_kernel, in_jnp, tree, index)

        def rebuilt(tree):
            slots = jnp.arange(capacity)
            in_range = ((slots - first) % capacity < changed) | (changed >= capacity)
            in_range = in_range | (wrapped & (age(state, slots) < history))
            current = sum_tree.get(tree, jnp.arange(num_rows)).reshape(capacity, num_envs)
            fresh = jnp.where(valid_mask(state), running_max(state), 0.0)
            return sum_tree.rebuild(tree, jnp.where(in_range[:, None], fresh, current).ravel())

        if whole is None:
            tree = jax.lax.cond(sync_fits(state), windowed, rebuilt, tree_of(state))
        else:
            tree = (rebuilt if whole else windowed)(tree_of(state))
        return state._replace(priority_nodes=tree.nodes, cursor=state.cursor.at[..., CURSOR_SYNCED].set(state.count))

    def update_priorities(state: ReplayState, index, td, alpha=None) -> ReplayState:
        """Leaves ``index [K]`` <- ``(|td| + eps)**alpha``, except for non-finite ``td [K]`` and
        rows whose leaf is 0 (not sampleable as of the last ``sync``); the running max follows.
        ``alpha`` defaults to the one the replay was built with. On CPU one kernel call unless
        ``kernels`` is off (``jaxdqn.kernels.replay``).

        Validity is read from the tree itself (once synced, a leaf is positive exactly on valid
        rows): the refresh then touches only the leaves' cache lines, not the flags' too.
        ``train_step`` syncs first, so there
        that is exactly the rows sampleable now; a row whose validity changed since the last
        sync is one that the next sync sets anew.
        """
        alpha = default_alpha if alpha is None else alpha
        operands = (state, jnp.asarray(index, jnp.int32), jnp.asarray(td, jnp.float32), jnp.asarray(alpha, jnp.float32))
        nodes, cursor = kernel_or_jnp(refresh_kernel, refresh_jnp, *operands)
        return state._replace(priority_nodes=nodes, cursor=cursor)

    def refresh_jnp(state: ReplayState, index, td, alpha):
        """``update_priorities``'s new ``(nodes, cursor)`` in jnp."""
        fresh = (jnp.abs(td) + priority_eps) ** alpha
        in_range = (index >= 0) & (index < num_rows)
        current = sum_tree.get(tree_of(state), jnp.where(in_range, index, 0))
        usable = jnp.isfinite(fresh) & in_range & (current > 0)
        tree = sum_tree.set(tree_of(state), jnp.where(usable, index, -1), fresh)
        largest = jnp.maximum(running_max(state), jnp.max(jnp.where(usable, fresh, 0.0)))
        return tree.nodes, state.cursor.at[..., CURSOR_MAX_PRIORITY].set(float_bits(largest))

    def refresh_kernel(state: ReplayState, index, td, alpha):
        """``refresh_jnp`` as one CPU kernel call."""
        from jaxdqn.kernels.replay import refresh_priorities

        return refresh_priorities(tree_of(state), state.cursor, index, td, alpha, priority_eps)

    return Replay(
        init=init,
        extend=extend,
        add=add,
        mark_newest_reset=mark_newest_reset,
        sample=sample,
        sync=sync if prioritized else None,
        sync_fits=sync_fits if prioritized else None,
        update_priorities=update_priorities if prioritized else None,
        valid_mask=valid_mask,
        prioritized=prioritized,
    )
