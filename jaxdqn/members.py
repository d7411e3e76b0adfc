"""One member's maths: the per-seed pure functions that ``jaxdqn.core`` vmaps over the member
axis ``S`` and jits.

Each takes the ``MemberSpec`` (the agent, replay and actor it wires, and the static sizes) first,
so ``core.compile_programs`` binds it with ``functools.partial``; a fork replaces one function here, or one
piece of the spec, and the batching, placement and compilation in ``core`` stay as they are.
Shapes are for one member.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import Any, NamedTuple, cast

import jax
import jax.numpy as jnp

from jaxdqn import policy
from jaxdqn.actors import Actor
from jaxdqn.agent.agent import Agent
from jaxdqn.agent.networks import noise_factors
from jaxdqn.replay.buffer import Replay
from jaxdqn.replay.state import ReplayState
from jaxdqn.state_paths import leaves, write
from jaxdqn.types import AgentState, TDErrors


class TrainState(NamedTuple):
    """Everything one seed's training needs on device.

    Acting lives on the host side of the step cycle (``jaxdqn.host.loop``): the actor's noise and
    scheduled values (epsilon) come in blocks from ``noise_key``, and its replay rows are staged there and written
    in bulk. ``acting_params`` lags ``agent.params`` by one update so that acting never waits for
    the update.
    """

    agent: AgentState
    replay: ReplayState
    noise_key: jax.Array  # [] typed PRNG key of the exploration noise blocks
    sample_key: jax.Array  # [] typed PRNG key of replay sampling
    pending_td: Any  # TDErrors or None: prioritised replay: the latest update's TD errors, written into
    # the priorities by the next train_step (so acting never waits for the update), else None
    actor_hyper: dict  # the actor's schedule values (``Actor.hyperparameters``), [] float32 each
    replay_hyper: dict  # the replay's (``Replay.hyperparameters``: gamma; alpha, beta0 if prioritised)
    acting_params: Any  # ``agent.params`` from before the latest update


class MemberSpec(NamedTuple):
    """The pieces and static sizes of one member's programs.

    ``beta_fn(env_step, beta0)``: the importance exponent of prioritised replay (``None``: 1).
    ``network_noise``: ``D``, the noise factors one acting pass of a noisy network takes per env
    (0: no noisy layers).
    """

    agent: Agent
    replay: Replay
    actor: Actor
    num_envs: int
    batch_size: int
    gradient_steps: int
    noise_block: int
    beta_fn: Callable | None
    network_noise: int = 0


def init_member(spec: MemberSpec, key, example_obs, member_values) -> TrainState:
    """A fresh ``TrainState`` from ``key``: every piece's hyperparameters at their built values,
    then this member's own written over them (``member_values``: state path -> ``[]`` value,
    ``jaxdqn.state_paths.write``)."""
    agent_key, noise_key, sample_key = jax.random.split(key, 3)
    agent_state = spec.agent.init(agent_key, example_obs)
    # NaN priorities leave their rows alone, so the first refresh is a no-op
    shape = (spec.gradient_steps, spec.batch_size)
    pending_td = (
        TDErrors(index=jnp.zeros(shape, jnp.int32), td=jnp.full(shape, jnp.nan, jnp.float32))
        if spec.replay.prioritized
        else None
    )
    state = TrainState(
        agent=agent_state,
        replay=spec.replay.init(example_obs),
        noise_key=noise_key,
        sample_key=sample_key,
        pending_td=pending_td,
        actor_hyper=leaves(spec.actor.hyperparameters),
        replay_hyper=leaves(spec.replay.hyperparameters),
        acting_params=agent_state.params,
    )
    return write(state, member_values)  # ``Core.init`` made them float32


def exploration_member(spec: MemberSpec, noise_key, env_step, actor_hyper):
    """The actor's block from ``env_step`` on: ``(next noise_key, noise [K, E, W] float32 (the
    actor's ``draw``: uniforms or normals), values [K] float32, network_noise [K, E, D] or None)``
    (``jaxdqn.actors``; the noise factors of noisy layers, ``networks.noise_factors``, one draw
    per env and step)."""
    key, block_key = jax.random.split(noise_key)
    noise = spec.actor.draw(block_key, (spec.noise_block, spec.num_envs, spec.actor.noise_width))
    values = spec.actor.schedule(env_step + jnp.arange(spec.noise_block), actor_hyper)
    network_noise = None
    if spec.network_noise:
        shape = (spec.noise_block, spec.num_envs, spec.network_noise)
        network_noise = noise_factors(jax.random.fold_in(block_key, 1), shape)
    return key, noise, values, network_noise


def greedy_member(q_values, params, obs):
    """``argmax_a Q(obs [N, ...])`` ``[N]`` int32 of the parameters ``params`` (noisy
    layers at their mean weights); ``q_values``: the network's ``jaxdqn.agent.QFunction``."""
    return policy.greedy_actions(q_values(params, obs))


def q_values_member(spec: MemberSpec, params, obs, network_noise=None):
    """``Q [N, A]`` of ``obs [N, ...]`` with a noisy network's ``network_noise [N, D]`` (one draw
    per row; ``None``: the mean weights), for acting on device."""
    return spec.agent.q_values.apply(params, obs, network_noise)


def sample_member(spec: MemberSpec, replay_state, sample_key, env_step, replay_hyper):
    """``gradient_steps`` batches ``[G, B, ...]`` and the next sampling key, with the member's
    discount and importance exponent (``replay_hyper``).

    The ``G`` batches are drawn by ``G`` calls on the unbatched storage, not by a vmap over the
    keys (the same draws): that vmap gives the storage a new axis (the replay kernels'
    ``expand_dims``), which made XLA's CPU compiler copy the whole storage after the row write,
    several times per update, at one member."""
    keys = jax.random.split(sample_key, spec.gradient_steps + 1)
    beta = spec.beta_fn(env_step, replay_hyper["beta0"]) if spec.beta_fn else 1.0
    gamma = replay_hyper["gamma"]
    batches = [spec.replay.sample(replay_state, key, spec.batch_size, beta, gamma) for key in keys[1:]]
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *batches), keys[0]


def refresh_member(spec: MemberSpec, replay_state, pending: TDErrors, replay_hyper):
    """The previous update's priorities written into the replay's sum tree, with the member's
    ``alpha``."""
    update_priorities = cast(Callable, spec.replay.update_priorities)  # set: the replay is prioritised
    return update_priorities(replay_state, pending.index.ravel(), pending.td.ravel(), replay_hyper["alpha"])


def train_member(spec: MemberSpec, params, agent_state, batches, log_metrics=True, member_axis=None):
    """``gradient_steps`` updates on ``batches [G, B, ...]``, one after the other ->
    ``(agent_state, metrics (means over the updates), priority [G, B])``; ``log_metrics`` and
    ``member_axis`` (the name of the vmap axis this runs under): as ``jaxdqn.agent.agent.update``'s. A Python loop
    (unrolled when traced): under ``lax.scan`` the same update took longer on CPU (MinAtar CNN and
    MLP alike), and ``G`` is small and fixed."""
    agent_state = agent_state._replace(params=params)
    priorities, step_metrics = [], []
    for g in range(spec.gradient_steps):
        batch = jax.tree.map(operator.itemgetter(g), batches)
        agent_state, priority, metrics = spec.agent.update(agent_state, batch, batch.weight, log_metrics, member_axis)
        priorities.append(priority)
        step_metrics.append(metrics)
    priority = jnp.stack(priorities)
    metrics = jax.tree.map(lambda *values: jnp.mean(jnp.stack(values)), *step_metrics)
    metrics["td_nonfinite"] = jnp.sum(~jnp.isfinite(priority))  # such values never reach the priorities
    return agent_state, metrics, priority
