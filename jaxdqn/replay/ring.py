"""The replay's storage: a preallocated ring of rows, and what each row can start.

Layout: one row per env per step, stored ``[C, E, ...]`` per seed (``[S, C, E, ...]`` once
``core`` vmaps it). A row holds the observation the action was taken in and one info record of
the action, the reward and flags that followed, and a RESET bit for a gymnasium NEXT_STEP reset
step (its action was ignored: never a transition); the record is ``Rows.info``'s, so a write is
one scatter for the observations and one for the records. The successor of row ``t`` is row
``t + 1`` of the same env, so each observation is stored once; at an episode end that next row is
the reset row, whose observation is the true final observation, which is what a truncation
bootstraps from.

Frame stacking (``frame_stack=K > 1``, pixel envs whose observation is ``[H, W, K]``, the last
``K`` frames channels-last): a row stores only its newest frame ``obs[..., -1]``, so each frame is
stored once instead of ``2K`` times (``K`` stack slots, again as the next observation), and the
stack of a row is rebuilt at sample time from the rows before it of the same env (``stacked``).
The previous ``K - 1`` frames come from the rows before, up to the episode start (the row after a
RESET row, or the first row written); older slots repeat the episode's first frame, which is what
``gymnasium.wrappers.FrameStackObservation`` (padding ``"reset"``) gives. Once the ring has
wrapped, the ``K - 1`` oldest rows of each env may miss frames that were overwritten, so they are
not sampleable (``(K - 1) / capacity`` of the rows).

Every function that depends on the sizes takes the ``ReplaySpec`` first (``make_replay`` binds it); samplers
(``jaxdqn.replay.samplers``) and the priority upkeep (``jaxdqn.replay.priorities``) read rows through the
queries here.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn.kernels.layout import CURSOR_COUNT, INFO_FLAGS, RESET, TERMINATED, TRUNCATED
from jaxdqn.replay import sum_tree
from jaxdqn.replay.state import ReplayState, Rows


@dataclasses.dataclass(frozen=True)
class ReplaySpec:
    """The static description of one seed's replay (validated by ``jaxdqn.replay.make_replay``).

    ``sampler`` names a registered sampler (``jaxdqn.replay.samplers.SAMPLERS``); ``prioritized``
    whether it reads a sum tree of priorities ``(|priority| + priority_eps)**alpha``, which the
    replay then keeps. ``sync_every``: the rows per env usually added between two priority syncs.
    ``kernels``: on CPU, run the sampled transitions, the priority refresh and the windowed sync
    as one kernel call each (``jaxdqn.kernels.replay``).
    """

    capacity: int
    num_envs: int
    n_step: int = 1
    gamma: float = 0.99
    sampler: str = "uniform"
    prioritized: bool = False
    alpha: float = 0.6
    priority_eps: float = 1e-6
    sync_every: int = 1
    frame_stack: int = 1
    kernels: bool = True

    @property
    def num_rows(self) -> int:
        """``C * E``: the rows, and the sum tree's leaves (flat index ``slot * E + env``)."""
        return self.capacity * self.num_envs

    @property
    def history(self) -> int:
        """The earlier rows a row's frame stack reads (``frame_stack - 1``)."""
        return self.frame_stack - 1

    @property
    def sync_rows(self) -> int:
        """Rows per env that a windowed priority sync recomputes."""
        return min(self.sync_every + 1, self.capacity)


def pack_info(action, reward, terminated, truncated, reset, xp=np):
    """``Rows.info [..., 3]`` float32 from ``[...]`` arrays: the action, the reward and the flag
    bits ``TERMINATED | TRUNCATED | RESET`` (whole numbers below 2**24, so exact in float32), in
    the order of ``jaxdqn.kernels.layout``'s ``INFO_ACTION``, ``INFO_REWARD``, ``INFO_FLAGS``.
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


def init(spec: ReplaySpec, example_obs) -> ReplayState:
    """Empty storage for observations like ``example_obs [*obs_shape]`` (with frame stacking,
    one frame per row: ``[C, E, *obs_shape[:-1]]``) and, when prioritised, an all-zero tree."""
    example_obs = jnp.asarray(example_obs)
    if spec.history and (example_obs.ndim == 0 or example_obs.shape[-1] != spec.frame_stack):
        raise ValueError(
            f"frame_stack={spec.frame_stack} needs observations whose last axis stacks {spec.frame_stack} frames; "
            f"got shape {example_obs.shape}."
        )
    frame_shape = example_obs.shape[:-1] if spec.history else example_obs.shape
    return ReplayState(
        obs=jnp.zeros((spec.capacity, spec.num_envs, *frame_shape), example_obs.dtype),
        info=jnp.zeros((spec.capacity, spec.num_envs, 3), jnp.float32),
        cursor=jnp.stack([0, 0, float_bits(1.0)]) if spec.prioritized else jnp.zeros((1,), jnp.int32),  # CURSOR_*
        priority_nodes=sum_tree.init(spec.num_rows).nodes if spec.prioritized else None,
    )


def extend(spec: ReplaySpec, state: ReplayState, rows: Rows, num_rows) -> ReplayState:
    """Write the first ``num_rows`` (may be traced) of ``rows [F, E, ...]`` after the newest row,
    one scatter for the observations and one for the info records; rows ``f >= num_rows`` aim
    past the ring and are dropped, so one program serves every count. Needs ``F <= capacity``."""
    num_staged = rows.info.shape[0]
    if num_staged > spec.capacity:
        raise ValueError(f"rows of {num_staged} steps cannot be written at once into capacity={spec.capacity}.")
    f = jnp.arange(num_staged)
    slots = jnp.where(f < num_rows, (state.count + f) % spec.capacity, spec.capacity)
    frames = rows.obs[..., -1] if spec.history else rows.obs
    return state._replace(
        obs=state.obs.at[slots].set(frames.astype(state.obs.dtype), mode="drop"),
        info=state.info.at[slots].set(rows.info.astype(jnp.float32), mode="drop"),
        cursor=state.cursor.at[..., CURSOR_COUNT].add(jnp.asarray(num_rows, jnp.int32)),
    )


def add(spec: ReplaySpec, state: ReplayState, obs, action, reward, terminated, truncated, reset) -> ReplayState:
    """One row per env (``[E, ...]`` each): ``extend`` with a single step."""
    info = pack_info(action, reward, terminated, truncated, reset, xp=jnp)
    return extend(spec, state, Rows(jnp.asarray(obs)[None], info[None]), 1)


def mark_newest_reset(spec: ReplaySpec, state: ReplayState) -> ReplayState:
    """Make the newest row of every env a RESET row (no transition starts there, and windows stop
    before it): for a step whose successor was lost (envs restarted on resume)."""
    newest = (state.count - 1) % spec.capacity
    flags = row_flags(state, newest, jnp.arange(spec.num_envs)) | RESET
    marked = state.info.at[newest, :, INFO_FLAGS].set(flags.astype(jnp.float32))
    return state._replace(info=jnp.where(state.count > 0, marked, state.info))


def row_flags(state: ReplayState, slot, env):
    """The flag bits (int32) of rows ``(slot, env)`` (broadcast together), from their records."""
    return state.info[slot, env, INFO_FLAGS].astype(jnp.int32)


def successors(spec: ReplaySpec, state: ReplayState, slot):
    """Rows written after each slot in ``slot`` (its ring distance to the newest row)."""
    return ((state.count - 1) % spec.capacity - slot) % spec.capacity


def age(spec: ReplaySpec, state: ReplayState, slot):
    """Rows written before each slot that are still stored (its ring distance to the oldest)."""
    return jnp.where(state.count > spec.capacity, (slot - state.count) % spec.capacity, slot)


def row_valid(spec: ReplaySpec, state: ReplayState, slot, env):
    """Whether rows ``(slot, env)`` (broadcast together) can start a transition: written, with a
    successor written after them, not a RESET row and, with frame stacking, with the rows its
    stack may read still stored."""
    written = slot < jnp.minimum(state.count, spec.capacity)
    valid = written & (successors(spec, state, slot) >= 1) & ((row_flags(state, slot, env) & RESET) == 0)
    if spec.history:
        valid = valid & ((state.count <= spec.capacity) | (age(spec, state, slot) >= spec.history))
    return valid


def valid_mask(spec: ReplaySpec, state: ReplayState):
    """``[C, E]`` bool: the rows that can start a transition now."""
    return row_valid(spec, state, jnp.arange(spec.capacity)[:, None], jnp.arange(spec.num_envs)[None, :])


def stacked(spec: ReplaySpec, state: ReplayState, slot, env):
    """Observations of rows ``(slot [N], env [N])``: the stored rows or, with frame stacking,
    their stacks ``[N, ..., K]`` rebuilt from the frames of the rows of the same episode before
    them (the earliest one repeated where the episode is younger than ``K``)."""
    if not spec.history:
        return state.obs[slot, env]
    capacity = spec.capacity
    # depth: the earlier rows of the same episode, up to K - 1, still stored
    depth, same_episode = jnp.zeros_like(slot), jnp.ones(slot.shape, bool)
    stored = age(spec, state, slot)
    for back in range(1, spec.frame_stack):
        earlier = (slot - back) % capacity
        same_episode = same_episode & (back <= stored) & ((row_flags(state, earlier, env) & RESET) == 0)
        depth = depth + same_episode
    offsets = jnp.minimum(jnp.arange(spec.history, -1, -1)[None, :], depth[:, None])  # [N, K], oldest first
    frames = state.obs[(slot[:, None] - offsets) % capacity, env[:, None]]  # [N, K, ...]
    return jnp.moveaxis(frames, 1, -1)
