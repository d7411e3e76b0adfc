"""Preallocated ring replay with n-step returns assembled at sample time.

Layout: one row per env per step, stored ``[C, E, ...]`` per seed (``[S, C, E, ...]`` once
``core`` vmaps it). A row holds the observation the action was taken in, the action, the reward
and flags that followed, and a RESET bit for a gymnasium NEXT_STEP reset step (its action was
ignored: never a transition). The successor of row ``t`` is row ``t + 1`` of the same env, so each
observation is stored once; at an episode end that next row is the reset row, whose observation
is the true final observation, which is what a truncation bootstraps from.

n-step handling: windows are built when sampling, from 1-step rows, so ``n`` can change without
refilling and the same path serves uniform and (later) prioritised sampling. A window from row
``i`` runs at most ``n`` steps, stops after a terminated (discount 0) or truncated (bootstrap from
the next row) row, and never reaches past the newest written row, so it cannot cross the cursor.
Uniform sampling: each draw takes the first non-RESET row among 8 candidates drawn uniformly over
the written rows that have a successor, which is exactly uniform over valid rows, in O(B) work
whatever the capacity (a prefix sum over the valid mask cost ~0.1 ms per 10k rows here). If all 8
candidates are RESET rows (probability p**8 for a share p of reset rows, ~1e-18 on CartPole), the
draw gets ``mask = 0`` and adds nothing to the loss.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdqn import targets
from jaxdqn.types import Batch, ReplayState

TERMINATED = 1
TRUNCATED = 2
RESET = 4
CANDIDATES = 8  # draws per sample; all 8 land on RESET rows with probability p**8


class Replay(NamedTuple):
    """Pure functions of one seed's replay buffer.

    - ``init(example_obs [*obs_shape]) -> ReplayState``
    - ``add(state, obs [E, ...], action [E], reward [E], terminated [E], truncated [E], reset [E])``
    - ``sample(state, key, batch_size) -> Batch`` (``batch_size`` is static)
    - ``valid_mask(state) -> [C, E] bool`` rows that can start a transition
    """

    init: Callable
    add: Callable
    sample: Callable
    valid_mask: Callable


def make_replay(*, capacity: int, num_envs: int, n_step: int = 1, gamma: float = 0.99) -> Replay:
    """Ring buffer of ``capacity`` rows for each of ``num_envs`` envs, n-step at sample time."""
    if n_step >= capacity:
        raise ValueError(f"n_step={n_step} must be smaller than capacity={capacity}.")

    def init(example_obs) -> ReplayState:
        example_obs = jnp.asarray(example_obs)
        return ReplayState(
            obs=jnp.zeros((capacity, num_envs, *example_obs.shape), example_obs.dtype),
            action=jnp.zeros((capacity, num_envs), jnp.int32),
            reward=jnp.zeros((capacity, num_envs), jnp.float32),
            flags=jnp.zeros((capacity, num_envs), jnp.uint8),
            count=jnp.zeros((), jnp.int32),
        )

    def add(state: ReplayState, obs, action, reward, terminated, truncated, reset) -> ReplayState:
        slot = state.count % capacity
        flags = (
            terminated.astype(jnp.uint8) * TERMINATED
            + truncated.astype(jnp.uint8) * TRUNCATED
            + reset.astype(jnp.uint8) * RESET
        )
        return ReplayState(
            obs=state.obs.at[slot].set(obs.astype(state.obs.dtype)),
            action=state.action.at[slot].set(action.astype(jnp.int32)),
            reward=state.reward.at[slot].set(reward.astype(jnp.float32)),
            flags=state.flags.at[slot].set(flags),
            count=state.count + 1,
        )

    def successors(state: ReplayState):
        """``[C]`` int32: rows written after each slot (ring distance to the newest row)."""
        newest = (state.count - 1) % capacity
        return (newest - jnp.arange(capacity)) % capacity

    def valid_mask(state: ReplayState):
        written = jnp.arange(capacity) < jnp.minimum(state.count, capacity)
        return (written & (successors(state) >= 1))[:, None] & ((state.flags & RESET) == 0)

    def window(state: ReplayState, slot, env, available):
        """n-step window of one row -> (G, Gamma, bootstrap slot)."""
        rows = (slot + jnp.arange(n_step)) % capacity
        flags = state.flags[rows, env]
        ended = (flags & (TERMINATED | TRUNCATED)) != 0
        ended_before = (jnp.cumsum(ended) - ended) > 0
        alive = (jnp.arange(n_step) < available) & ~ended_before
        terminated = (flags & TERMINATED) != 0
        discount = jnp.where(alive, gamma * (1.0 - terminated), 1.0)
        reward = jnp.where(alive, state.reward[rows, env], 0.0)
        ret, bootstrap_discount = targets.n_step_return(reward, discount)
        return ret, bootstrap_discount, (slot + jnp.sum(alive)) % capacity

    def sample(state: ReplayState, key, batch_size: int) -> Batch:
        size = jnp.minimum(state.count, capacity)
        oldest = jnp.where(state.count > capacity, state.count % capacity, 0)
        # Candidates are uniform over the (size - 1) * E rows that have a successor; the first
        # one that is not a RESET row is the draw.
        candidates = jax.random.randint(key, (batch_size, CANDIDATES), 0, jnp.maximum(size - 1, 1) * num_envs)
        slots, envs = (oldest + candidates // num_envs) % capacity, candidates % num_envs
        ok = (state.flags[slots, envs] & RESET) == 0
        first = jnp.argmax(ok, axis=1)
        pick = jnp.arange(batch_size)
        slot, env = slots[pick, first], envs[pick, first]
        available = size - 1 - candidates[pick, first] // num_envs  # successors written after it
        ret, discount, boot = jax.vmap(window, in_axes=(None, 0, 0, 0))(state, slot, env, available)
        return Batch(
            obs_tm1=state.obs[slot, env],
            a_tm1=state.action[slot, env],
            r_t=ret.astype(jnp.float32),
            discount_t=discount.astype(jnp.float32),
            obs_t=state.obs[boot, env],
            index=(slot * num_envs + env).astype(jnp.int32),
            mask=ok[pick, first].astype(jnp.float32),
        )

    return Replay(init=init, add=add, sample=sample, valid_mask=valid_mask)
