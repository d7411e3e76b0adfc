"""The only module that jits: per-seed pure functions vmapped over a leading seed axis ``S``.

Step cycle (one host<->device round trip per env step, the actions): ``act_step`` writes the
pending row of step t-1 (now that its reward and flags are known), acts on the observation of
step t and returns the actions; every ``train_freq`` steps ``train_step`` samples a batch
(a quick read of the replay) and dispatches the update, and the host goes on stepping the envs.
Acting uses the parameters from before the latest update (``TrainState.acting_params``, one
update old), so the update and acting never wait for each other; with an ``actor_placement`` and
a ``learner_placement`` on two devices (two CPU devices on a 2-core machine) the update then runs
on one core while the host and ``act_step`` use the other. A placement may also be a
``NamedSharding`` of the member axis over a mesh of devices: every state leaf then lives sharded
across them and the jitted calls run SPMD, with the same per-member results. Exploration noise
comes from a block of uniforms that ``refill_noise`` redraws every ``noise_block`` steps, because
a per-step program that contains device RNG costs several times more than one that only reads an
array.

With prioritised replay, ``train_step`` first syncs the priorities with the rows added since the
last call and writes the previous update's TD errors into them, then samples: the order of the
textbook algorithm (sample, update, refresh, sample), with the refresh moved to the start of the
next call so that dispatching it never waits for the update. Rows added in between enter at the
max priority from before that refresh.

Entry points take only the leaves they need and donate what they replace (replay and actor into
``act_step``; the learner state but its parameters, which acting still reads, into the update),
so no buffer is copied; shapes and dtypes are fixed at ``init``, so each entry point compiles once.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp

from jaxdqn import policy
from jaxdqn.agent import Agent
from jaxdqn.replay import Replay
from jaxdqn.types import ActorState, Hyper, TDErrors, TrainState

ACTOR_FIELDS = ("replay", "actor", "noise_key", "sample_key", "pending_td", "hyper", "acting_params")


def seed_keys(seed: int, num_seeds: int, first: int = 0) -> jax.Array:
    """``[num_seeds]`` typed keys; key ``s`` is ``fold_in(key(seed), first + s)``, so seed ``s``
    gets the same stream whether it runs alone or inside any batch."""
    return member_keys(seed, jnp.arange(first, first + num_seeds))


def member_keys(seed: int, seed_index) -> jax.Array:
    """``[M]`` typed keys for members whose seed indices are ``seed_index [M]``: every member
    with seed index ``i`` (whatever its setting) gets the stream of seed ``i`` of a plain run."""
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.key(seed), jnp.asarray(seed_index))


class Core(NamedTuple):
    """Jitted, seed-batched entry points. Host arrays are ``[S, E, ...]``.

    - ``init(keys [S], example_obs [*obs_shape], hyper=None) -> TrainState``; ``hyper [S, K]``
      gives every member its own packed ``Hyper`` (default: ``make_core``'s for all)
    - ``act_step(state, obs [S,E,...], reward [S,E], terminated [S,E], truncated [S,E])
      -> (state, actions [S,E] int32)``; reward and flags are those of the previous step
      (zeros/False at the first call). Call ``refill_noise`` first whenever the env step
      ``t > 0`` is a multiple of ``noise_block``.
    - ``refill_noise(state) -> state``
    - ``train_step(state) -> (state, metrics {name: [S]})``: refreshes the priorities from the
      previous update (prioritised replay), samples ``gradient_steps`` batches, dispatches the
      update, and moves the pre-update parameters to ``acting_params``
    - ``greedy_actions(params [S,P], obs [S,N,...]) -> [S,N] int32``
    - ``epsilon(state) -> [S]`` each member's exploration epsilon now
    """

    init: Callable
    act_step: Callable
    refill_noise: Callable
    train_step: Callable
    greedy_actions: Callable
    epsilon: Callable
    noise_block: int


def make_core(
    *,
    agent: Agent,
    replay: Replay,
    num_envs: int,
    batch_size: int,
    epsilon_fn: Callable,
    hyper: Hyper,
    gradient_steps: int = 1,
    noise_block: int = 256,
    beta_fn: Callable | None = None,
    actor_placement: jax.Device | jax.sharding.Sharding | None = None,
    learner_placement: jax.Device | jax.sharding.Sharding | None = None,
) -> Core:
    """Wire agent, replay and exploration schedule into S-member calls.

    ``epsilon_fn(env_step, start_e, end_e, exploration_fraction)`` and ``beta_fn(env_step,
    beta0)`` (the importance exponent of prioritised replay; default 1) read their values from
    each member's ``Hyper``; ``hyper`` is the default for every member.

    ``actor_placement`` holds replay and acting; ``learner_placement`` holds the agent and runs
    the update (a device, or a sharding of the leading member axis; both default to JAX's
    default device).
    """
    actor_placement = actor_placement or jax.devices()[0]
    learner_placement = learner_placement or actor_placement

    def draw_noise(key):
        return jax.random.uniform(key, (noise_block, num_envs, 2))

    def init_one(key, example_obs, hyper_vector) -> TrainState:
        h = Hyper.unpack(hyper_vector)
        agent_key, noise_key, first_block_key, sample_key = jax.random.split(key, 4)
        actor = ActorState(
            obs=jnp.zeros((num_envs, *example_obs.shape), example_obs.dtype),
            action=jnp.zeros((num_envs,), jnp.int32),
            reset=jnp.ones((num_envs,), bool),  # the first pending row is a placeholder
            noise=draw_noise(first_block_key),
            step=jnp.zeros((), jnp.int32),
        )
        agent_state = agent.init(agent_key, example_obs, h)
        # NaN TD errors leave their rows alone, so the first refresh is a no-op
        pending_td = (
            TDErrors(
                index=jnp.zeros((gradient_steps, batch_size), jnp.int32),
                td=jnp.full((gradient_steps, batch_size), jnp.nan, jnp.float32),
            )
            if replay.prioritized
            else None
        )
        return TrainState(
            agent=agent_state,
            replay=replay.init(example_obs),
            actor=actor,
            noise_key=noise_key,
            sample_key=sample_key,
            pending_td=pending_td,
            hyper=hyper_vector,
            acting_params=agent.params_tree(agent_state.params, actor.obs),
        )

    def epsilon_one(step, hyper_vector):
        h = Hyper.unpack(hyper_vector)
        return epsilon_fn(step, h.start_e, h.end_e, h.exploration_fraction)

    def act_one(params, actor: ActorState, replay_state, hyper_vector, obs, reward, terminated, truncated):
        replay_state = replay.add(replay_state, actor.obs, actor.action, reward, terminated, truncated, actor.reset)
        u = actor.noise[actor.step % noise_block]
        epsilon = epsilon_one(actor.step, hyper_vector)
        actions = policy.epsilon_greedy(agent.network.apply(params, obs), epsilon, u[:, 0], u[:, 1])
        actor = actor._replace(obs=obs, action=actions, reset=terminated | truncated, step=actor.step + 1)
        return actor, replay_state, actions

    def refill_one(noise_key):
        key, block_key = jax.random.split(noise_key)
        return draw_noise(block_key), key

    def sample_one(replay_state, sample_key, env_step, hyper_vector):
        """``gradient_steps`` batches ``[G, B, ...]`` and the next sampling key."""
        h = Hyper.unpack(hyper_vector)
        keys = jax.random.split(sample_key, gradient_steps + 1)
        beta = beta_fn(env_step, h.beta0) if beta_fn else 1.0
        batches = jax.vmap(lambda k: replay.sample(replay_state, k, batch_size, beta, h.gamma))(keys[1:])
        return batches, keys[0]

    update_priorities = cast(Callable, replay.update_priorities)  # both set when prioritised
    sync, sync_fits = cast(Callable, replay.sync), cast(Callable, replay.sync_fits)

    def refresh_and_sample_one(replay_state, sample_key, env_step, pending: TDErrors, hyper_vector):
        alpha = Hyper.unpack(hyper_vector).alpha
        replay_state = update_priorities(replay_state, pending.index.ravel(), pending.td.ravel(), alpha)
        return (replay_state, *sample_one(replay_state, sample_key, env_step, hyper_vector))

    def sync_all_seeds(replay_states):
        """One ``lax.cond`` for all seeds (a per-seed one under vmap would run both paths)."""
        return jax.lax.cond(
            jnp.all(jax.vmap(sync_fits)(replay_states)),
            jax.vmap(lambda r: sync(r, whole=False)),
            jax.vmap(lambda r: sync(r, whole=True)),
            replay_states,
        )

    def prioritized_sample(replay_states, sample_keys, env_steps, pending: TDErrors, hyper_vectors):
        synced = sync_all_seeds(replay_states)
        return jax.vmap(refresh_and_sample_one)(synced, sample_keys, env_steps, pending, hyper_vectors)

    def train_one(params, agent_state, batches):
        """``gradient_steps`` updates on ``batches [G, B, ...]``, one after the other. A Python
        loop (unrolled when traced): under ``lax.scan`` the same update took 1.5x as long on
        CPU (MinAtar CNN and MLP alike), and ``G`` is small and fixed."""
        agent_state = agent_state._replace(params=params)
        tds, step_metrics = [], []
        for g in range(gradient_steps):
            batch = jax.tree.map(operator.itemgetter(g), batches)
            agent_state, td, metrics = agent.update(agent_state, batch, batch.weight)
            tds.append(td)
            step_metrics.append(metrics)
        td = jnp.stack(tds)
        metrics = jax.tree.map(lambda *values: jnp.mean(jnp.stack(values)), *step_metrics)
        metrics["td_nonfinite"] = jnp.sum(~jnp.isfinite(td))  # such errors never reach the priorities
        return agent_state, metrics, td

    init_jit = jax.jit(jax.vmap(init_one, in_axes=(0, None, 0)))
    act_jit = jax.jit(jax.vmap(act_one), donate_argnums=(1, 2))
    refill_jit = jax.jit(jax.vmap(refill_one))
    if replay.prioritized:
        sample_jit = jax.jit(prioritized_sample, donate_argnums=(0, 1, 3))
    else:
        sample_jit = jax.jit(jax.vmap(sample_one), donate_argnums=1)
    train_jit = jax.jit(jax.vmap(train_one), donate_argnums=1)
    params_tree_jit = jax.jit(jax.vmap(agent.params_tree))
    epsilon_jit = jax.jit(jax.vmap(epsilon_one))
    greedy_jit = jax.jit(jax.vmap(lambda p, o: jnp.argmax(agent.q_values(p, o), axis=-1).astype(jnp.int32)))

    def init(keys, example_obs, hyper_vectors=None) -> TrainState:
        if hyper_vectors is None:
            hyper_vectors = jnp.tile(hyper.pack(), (keys.shape[0], 1))
        state = init_jit(keys, jnp.asarray(example_obs), jnp.asarray(hyper_vectors, jnp.float32))
        return state._replace(
            agent=jax.device_put(state.agent, learner_placement),
            **jax.device_put({k: getattr(state, k) for k in ACTOR_FIELDS}, actor_placement),
        )

    def act_step(state: TrainState, obs, reward, terminated, truncated):
        actor, replay_state, actions = act_jit(
            state.acting_params, state.actor, state.replay, state.hyper, obs, reward, terminated, truncated
        )
        return state._replace(actor=actor, replay=replay_state), actions

    def refill_noise(state: TrainState) -> TrainState:
        noise, noise_key = refill_jit(state.noise_key)
        return state._replace(actor=state.actor._replace(noise=noise), noise_key=noise_key)

    def to_device(tree, device):
        # device_put costs ~18 us per leaf even onto the device a leaf is already on
        return tree if actor_placement == learner_placement else jax.device_put(tree, device)

    def train_step(state: TrainState):
        replay_state = state.replay
        if replay.prioritized:
            pending = state.pending_td._replace(td=to_device(state.pending_td.td, actor_placement))
            replay_state, batches, sample_key = sample_jit(
                replay_state, state.sample_key, state.actor.step, pending, state.hyper
            )
        else:
            batches, sample_key = sample_jit(replay_state, state.sample_key, state.actor.step, state.hyper)
        params = state.agent.params  # acting goes on with these while the update runs
        acting_params = params_tree_jit(to_device(params, actor_placement), state.actor.obs)
        without_params = state.agent._replace(params=None)  # type: ignore[arg-type]  # donated without them
        agent_state, metrics, td = train_jit(params, without_params, to_device(batches, learner_placement))
        pending_td = TDErrors(index=batches.index, td=td) if replay.prioritized else None
        return state._replace(
            agent=agent_state,
            replay=replay_state,
            sample_key=sample_key,
            pending_td=pending_td,
            acting_params=acting_params,
        ), metrics

    return Core(
        init=init,
        act_step=act_step,
        refill_noise=refill_noise,
        train_step=train_step,
        greedy_actions=greedy_jit,
        epsilon=lambda state: epsilon_jit(state.actor.step, state.hyper),
        noise_block=noise_block,
    )
