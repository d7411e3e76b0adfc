"""Samplers: how a batch of n-step transitions is drawn from the ring (``jaxdqn.replay.ring``).

A sampler is ``sample(spec, state, key, batch_size, beta, gamma) -> Batch`` (``batch_size``
static; ``beta`` the importance exponent, ``gamma`` the discount, both possibly traced),
registered by name in ``SAMPLERS`` with whether it reads the sum tree of priorities
(``Sampler.prioritized``: the replay then keeps one, ``jaxdqn.replay.priorities``). ``make_replay``
picks one by its ``mode`` (``ReplaySpec.sampler``, ``ReplayConfig.mode``); a new one is
``register_sampler(name, Sampler(...))`` (a ``jaxdqn.registry.Registry``).

n-step windows are built here, at sample time, from 1-step rows, so ``n`` can change without
refilling and every sampler shares one path (``transitions``). A window from row ``i`` runs at
most ``n`` steps, stops after a terminated (discount 0) or truncated (bootstrap from the next
row) row, and never reaches past the newest written row, so it cannot cross the cursor. It also
stops before a RESET row, bootstrapping from its observation (the true successor): a RESET row
normally follows an episode end anyway, but a run resumed without env state marks the step it
lost RESET in the middle of an episode (see ``jaxdqn.host.training``).

``uniform``: each draw takes the first valid row among ``CANDIDATES`` drawn uniformly over the
written rows that have a successor, which is exactly uniform over valid rows, in O(B) work
whatever the capacity (a prefix sum over the valid mask would cost O(capacity)). If all are
invalid (RESET rows, or with stacked frames rows whose history was overwritten: probability
``p**4`` for a share ``p`` of such rows, below 1e-4 for episodes of 10 steps or more), the draw
gets ``weight = 0`` and adds nothing to the loss. Four rather than eight, because the
candidates' random bits (XLA:CPU runs threefry as a rolled loop) are a noticeable part of a small
update.

``latest``: no experience replay, the newest ``batch_size`` transitions (``sample_latest``).

``prioritized`` (Schaul et al. 2016): rows drawn stratified from the sum tree, ``P(i) = p_i / sum
p``; a leaf is positive exactly while its row is valid, so sampling never sees a row without a
successor. Importance weights are ``(N * P(i))**-beta`` over the ``N`` valid rows, divided by the
batch's largest (``importance_weights``).

CPU kernels: on CPU the transitions of a sample (n-step windows, importance weights, both
observations; with prioritised sampling the sum tree's stratified draw too) run as one kernel
call (``jaxdqn.kernels.replay``), because XLA:CPU pays a fixed latency per dependent kernel and
the jnp programs chain about a dozen (and it splits a small fusion that reads a large buffer
into thread-pool tasks, a fork-join each). The jnp programs stay the definition: they run on
every other platform and with ``kernels=False``, and the tests hold the kernels to them.
Frame-stacked buffers sample in jnp.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp

from jaxdqn.kernels import dispatch
from jaxdqn.kernels.layout import INFO_ACTION, INFO_FLAGS, INFO_REWARD, RESET, TERMINATED, TRUNCATED
from jaxdqn.registry import Registry
from jaxdqn.replay import ring, sum_tree
from jaxdqn.replay.ring import ReplaySpec
from jaxdqn.replay.state import ReplayState
from jaxdqn.types import Batch

CANDIDATES = 4  # candidates per uniform draw; all 4 are invalid with probability p**4


class Sampler(NamedTuple):
    """``sample(spec, state, key, batch_size, beta, gamma) -> Batch``; ``prioritized``: whether
    it reads ``ReplayState.priorities`` (the replay keeps the sum tree only then)."""

    sample: Callable
    prioritized: bool = False


def importance_weights(priority, beta):
    """``[B]`` importance weights of draws made with probabilities ``P(i) = p_i / sum_j p_j``
    from their priorities ``p = priority [B]``: ``(N * P(i))**-beta / max_k (N * P(k))**-beta``,
    computed as ``(p_i / min_k p_k)**-beta`` (``N`` and the total cancel, so no pass over the
    buffer counts its rows); draws of priority 0 (no valid row) get weight 0. Uniform draws are
    ``p = 1`` on valid rows with ``beta = 0``: weight 1.
    """
    smallest = jnp.min(jnp.where(priority > 0, priority, jnp.inf))
    return jnp.where(priority > 0, (priority / smallest) ** -beta, 0.0)


def window_jnp(spec: ReplaySpec, state: ReplayState, rows, priority, beta, gamma):
    """``(obs_tm1, a_tm1, r_t, discount_t, obs_t, weight)`` of the n-step windows that start at
    buffer rows ``rows [B]`` (``slot * E + env``), drawn with probabilities proportional to
    ``priority [B]`` (``importance_weights``).

    ``G = sum_j alive_j * prod_{k<j} d_k * r_j`` and ``Gamma = prod_{alive k} d_k`` with
    ``d_k = gamma * (1 - terminated_k)``, where step ``j`` is alive if it has been written
    (``j < successors``), is not a RESET row and no earlier step of the window ended its episode;
    the target bootstraps from the row after the last alive step. The loop over the ``n`` columns
    is unrolled into elementwise work that XLA fuses into one kernel (a scan or cumsum over ``n``
    costs a kernel each).
    """
    num_envs, capacity = spec.num_envs, spec.capacity
    slot, env = rows // num_envs, rows % num_envs
    available = ring.successors(spec, state, slot)  # rows written after each start row
    steps = (slot[:, None] + jnp.arange(spec.n_step)) % capacity  # [B, n] the window's rows
    records = state.info[steps, env[:, None]]  # [B, n, 3]
    flags, rewards = records[..., INFO_FLAGS].astype(jnp.int32), records[..., INFO_REWARD]
    ret, discount = jnp.zeros(slot.shape, jnp.float32), jnp.ones(slot.shape, jnp.float32)
    alive, length = jnp.ones(slot.shape, bool), jnp.zeros_like(slot)
    for j in range(spec.n_step):
        alive = alive & (j < available) & ((flags[:, j] & RESET) == 0)
        ret = ret + jnp.where(alive, discount * rewards[:, j], 0.0)
        length = length + alive
        terminated = (flags[:, j] & TERMINATED) != 0
        discount = jnp.where(alive, discount * gamma * (1.0 - terminated), discount)
        alive = alive & ((flags[:, j] & (TERMINATED | TRUNCATED)) == 0)
    ends = jnp.concatenate([slot, (slot + length) % capacity])  # one gather for both ends
    obs = ring.stacked(spec, state, ends, jnp.concatenate([env, env]))
    batch_size = slot.shape[0]
    weight = importance_weights(priority, beta)
    action = state.info[slot, env, INFO_ACTION].astype(jnp.int32)
    return obs[:batch_size], action, ret, discount, obs[batch_size:], weight


def window_kernel(spec: ReplaySpec, state: ReplayState, rows, priority, beta, gamma):
    """``window_jnp`` as one CPU kernel call (``jaxdqn.kernels.replay``)."""
    from jaxdqn.kernels.replay import n_step_transitions

    return n_step_transitions(state.obs, state.info, state.cursor, rows, priority, beta, gamma, spec.n_step)


def transitions(spec: ReplaySpec, state: ReplayState, rows, priority, beta, gamma) -> Batch:
    """The n-step transitions that start at buffer rows ``rows [B]`` (``window_jnp``), on CPU as
    one kernel call unless frames are stacked or ``spec.kernels`` is off."""
    rows, priority = rows.astype(jnp.int32), priority.astype(jnp.float32)
    beta, gamma = jnp.asarray(beta, jnp.float32), jnp.asarray(gamma, jnp.float32)
    operands = (state, rows, priority, beta, gamma)
    use_kernel = spec.kernels and not spec.history
    window = dispatch.kernel_or_definition(
        partial(window_kernel, spec), partial(window_jnp, spec), *operands, use_kernel=use_kernel
    )
    obs_tm1, a_tm1, r_t, discount_t, obs_t, weight = window
    return Batch(obs_tm1, a_tm1, r_t, discount_t, obs_t, index=rows, weight=weight)


def sample_uniform(spec: ReplaySpec, state: ReplayState, key, batch_size: int, beta, gamma) -> Batch:
    """Uniform over the valid rows (``CANDIDATES`` per draw, see the module docstring); ``beta``
    is unused (every weight is 1, or 0 for a draw that found no valid row)."""
    num_envs, capacity = spec.num_envs, spec.capacity
    size = jnp.minimum(state.count, capacity)
    oldest = jnp.where(state.count > capacity, state.count % capacity, 0)
    # Candidates are uniform over the (size - 1) * E rows that have a successor; the first valid
    # one (not a RESET row, nor one whose frames were overwritten) is the draw.
    candidates = jax.random.randint(key, (batch_size, CANDIDATES), 0, jnp.maximum(size - 1, 1) * num_envs)
    slots, envs = (oldest + candidates // num_envs) % capacity, candidates % num_envs
    ok = ring.row_valid(spec, state, slots, envs)
    first = jnp.argmax(ok, axis=1)
    pick = jnp.arange(batch_size)
    rows = slots[pick, first] * num_envs + envs[pick, first]
    return transitions(spec, state, rows, ok[pick, first], 0.0, gamma)  # weight 1 if valid, else 0


def sample_latest(spec: ReplaySpec, state: ReplayState, key, batch_size: int, beta, gamma) -> Batch:
    """No experience replay (the ablation "DQN without ER"): the newest ``batch_size`` rows that
    have a successor, ``E`` per vector step going back from the newest, every env's; ``key`` and
    ``beta`` are unused. A RESET row among them (or one whose history was overwritten) gets
    ``weight = 0``, so an update may see a few fewer than ``batch_size`` transitions."""
    draw = jnp.arange(batch_size)
    back, envs = draw // spec.num_envs, draw % spec.num_envs
    slots = (state.count - 2 - back) % spec.capacity
    valid = ring.row_valid(spec, state, slots, envs) & (back < state.count - 1)
    return transitions(spec, state, slots * spec.num_envs + envs, valid, 0.0, gamma)


def sample_prioritized(spec: ReplaySpec, state: ReplayState, key, batch_size: int, beta, gamma) -> Batch:
    """Rows drawn stratified from the sum tree, then their transitions; on CPU (threefry keys, no
    frame stacking) both in one kernel call (``kernels.replay.prioritized_transitions``)."""
    key = sum_tree.typed_key(key)
    beta, gamma = jnp.asarray(beta, jnp.float32), jnp.asarray(gamma, jnp.float32)

    def draw_then_assemble(state, key, beta, gamma):
        tree = cast(sum_tree.SumTree, state.priorities)
        index, priority = sum_tree.sample_with_priorities(tree, key, batch_size)
        return transitions(spec, state, index, priority, beta, gamma)

    def in_one_kernel(state, key, beta, gamma):
        from jaxdqn.kernels.replay import prioritized_transitions

        storage = (state.obs, state.info, state.cursor, state.priorities)
        obs_tm1, a_tm1, r_t, discount_t, obs_t, index, weight = prioritized_transitions(
            *storage, jax.random.key_data(key), beta, gamma, spec.n_step, batch_size
        )
        return Batch(obs_tm1, a_tm1, r_t, discount_t, obs_t, index=index, weight=weight)

    use_kernel = spec.kernels and not spec.history and sum_tree.kernels_draw(key)
    return dispatch.kernel_or_definition(
        in_one_kernel, draw_then_assemble, state, key, beta, gamma, use_kernel=use_kernel
    )


SAMPLERS = Registry(
    "mode",
    "jaxdqn.replay.samplers.register_sampler",
    {
        "uniform": Sampler(sample_uniform),
        "prioritized": Sampler(sample_prioritized, prioritized=True),
        "latest": Sampler(sample_latest),
    },
)
# ``register_sampler(name, Sampler(...))`` makes it ``make_replay(mode=name)`` (``--replay.mode name``)
register_sampler = SAMPLERS.register
