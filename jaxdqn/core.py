"""The only module that jits: per-seed pure functions vmapped over a leading seed axis ``S``.

Step cycle (``jaxdqn.host.loop``): the host acts, steps the envs and stages each completed replay row
in numpy; every ``train_freq`` steps ``train_step`` writes the staged rows, samples and updates
in one program, dispatched asynchronously while the host goes on stepping. So the only device
work per env step is acting itself, and MLP networks act in numpy (``jaxdqn.host_acting``): no
jitted call at all per env step (a jitted act with its replay writes costs more than the env
step itself). Other
networks compute their greedy actions with ``greedy_actions`` on the actor device. Either way
the host's exploration block (``jaxdqn.host.loop.ExplorationBlock``) makes the epsilon-greedy choice,
so only the observations cross per step, and acting uses
``TrainState.acting_params``, the parameters from before the latest update (one update old), so
acting never waits for the update in flight; with an ``actor_placement`` and a
``learner_placement`` on two devices (two CPU devices on a 2-core machine) the update then runs
on one core while the host acts on the other. A placement may also be a ``NamedSharding`` of
the member axis over a mesh of devices: every state leaf then lives sharded across them and the
jitted calls run SPMD, with the same per-member results. Exploration randomness comes in blocks:
``exploration`` draws the uniforms and epsilons of the next ``noise_block`` steps in one call,
because a per-step program that contains device RNG costs several times more than one that only
reads an array. XLA:CPU's dispatch of an update waits while the previous update still runs (a
many-seed update outlasts its ``train_freq`` vector steps on the host), so with many seeds
the update's own compute sets the pace; acting and env stepping overlap it all the same.

With prioritised replay, ``train_step`` first syncs the priorities with the rows added since the
last call and writes the previous update's TD errors into them, then samples: the order of the
textbook algorithm (sample, update, refresh, sample), with the refresh moved to the start of the
next call so that dispatching it never waits for the update. Rows added in between enter at the
max priority from before that refresh.

Entry points take only the leaves they need and donate what they replace (the replay, and the
learner state but its parameters, which acting still reads), so no buffer is copied; shapes and
dtypes are fixed at ``init``, and the count of staged rows is an array, so each entry point
compiles once.

The update's program is the largest of a run (seconds of XLA compilation, after loading
numba and its replay kernels), and it is not needed until learning starts, so
``compile_ahead`` compiles it in a background thread from the shapes ``init`` will make, while
the main thread compiles ``init`` and the exploration block and steps the first envs.
"""

from __future__ import annotations

import concurrent.futures
import functools
import operator
from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn import policy
from jaxdqn.agent import Agent
from jaxdqn.host_acting import HostQ, supports
from jaxdqn.replay import Replay
from jaxdqn.types import Hyper, Rows, TDErrors, TrainState

# For programs that run once (``init``): unoptimised code generation compiles several times
# faster, and a program that runs once gains nothing from optimisation.
ONE_SHOT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def seed_keys(seed: int, num_seeds: int, first: int = 0) -> jax.Array:
    """``[num_seeds]`` typed keys; key ``s`` is ``fold_in(key(seed), first + s)``, so seed ``s``
    gets the same stream whether it runs alone or inside any batch."""
    return member_keys(seed, np.arange(first, first + num_seeds))


@jax.jit
def _member_keys(seed, seed_index):
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.key(seed), seed_index)


def member_keys(seed: int, seed_index) -> jax.Array:
    """``[M]`` typed keys for members whose seed indices are ``seed_index [M]``: every member
    with seed index ``i`` (whatever its setting) gets the stream of seed ``i`` of a plain run.
    One program (made op by op, the keys cost a run five compilations); ``jax.random.key``
    keeps a seed's low 32 bits, as here."""
    return _member_keys(np.uint32(seed % 2**32), np.asarray(seed_index, np.int32))


class Core(NamedTuple):
    """Jitted, seed-batched entry points. Host arrays are ``[S, E, ...]``.

    - ``init(keys [S], example_obs [*obs_shape], hyper=None) -> TrainState``; ``hyper [S, K]``
      gives every member its own packed ``Hyper`` (default: ``make_core``'s for all)
    - ``exploration(state, env_step) -> (state, noise [S, K, E, 2], epsilon [S, K])``: the
      uniforms (explore?, which action) and each member's epsilon for the ``K = noise_block``
      vector steps from ``env_step`` on
    - ``add_rows(state, rows: Rows [S, F, E, ...], num_rows) -> state``: writes the first
      ``num_rows`` staged steps into the replay
    - ``train_step(state, rows, num_rows, env_step) -> (state, metrics {name: [S]})``: writes the
      staged rows, refreshes the priorities from the previous update (prioritised replay),
      samples ``gradient_steps`` batches and dispatches the update; the pre-update parameters
      become ``acting_params``. ``env_step`` (vector steps acted) drives the beta schedule.
    - ``mark_newest_reset(state) -> state``: every env's newest row becomes a RESET row
    - ``greedy_actions(params [S,P], obs [S,N,...]) -> [S,N] int32``: argmax of Q, where
      ``params`` live (device acting passes ``state.acting_params``, evaluation the learner's)
    - ``host_q``: a ``HostQ`` factory ``(example_obs) -> HostQ`` when the network can act on the
      host in numpy, else ``None``
    - ``compile_ahead(init_args, rows, eval_obs=None)``: compiles, in a background thread,
      ``train_step``'s program for the state that ``init(*init_args)`` makes and for ``rows``
      (arrays or ``jax.ShapeDtypeStruct``) and, given ``eval_obs [S, N, ...]``, the evaluation's
      ``greedy_actions`` on the learner's parameters (thread ``COMPILE_AHEAD_THREAD``); the first ``train_step`` and
      ``greedy_actions`` calls wait for their program (and raise what its compilation raised)
    """

    init: Callable
    exploration: Callable
    add_rows: Callable
    train_step: Callable
    mark_newest_reset: Callable
    greedy_actions: Callable
    host_q: Callable | None
    noise_block: int
    compile_ahead: Callable


# the thread that compiles ahead (``Core.compile_ahead``): the one worker of an executor named
# so, whose log records carry its name
COMPILE_AHEAD_PREFIX = "jaxdqn-compile-ahead"
COMPILE_AHEAD_THREAD = f"{COMPILE_AHEAD_PREFIX}_0"


def after_compiled(fn: Callable, pending: dict, name: str) -> Callable:
    """``fn``, whose first call waits for ``pending[name]`` (a background compilation of its
    program, see ``Core.compile_ahead``) when there is one, and raises what it raised."""

    @functools.wraps(fn)
    def call(*args):
        if name in pending:
            pending.pop(name).result()
        return fn(*args)

    return call


def per_shard(learn: Callable, placement) -> Callable:
    """``learn`` run by each device on its own members where ``placement`` shards the member
    axis (``jax.shard_map``), else ``learn`` itself.

    Members never communicate, so this changes no result; it keeps the replay's CPU kernels
    (``jaxdqn.kernels.replay``, ``jaxdqn.kernels.sum_tree``) on local arrays, where XLA, which
    cannot partition a custom call, would gather every member's buffer onto each device around
    each kernel (a CartPole run of 16 sharded seeds: 22-24k SPS that way, ~37k this way). The
    last two arguments (row count and env step) are the same for all members.
    """
    if not isinstance(placement, jax.sharding.NamedSharding):
        return learn
    members, shared = placement.spec, jax.sharding.PartitionSpec()
    in_specs = (members,) * 6 + (shared, shared)
    return jax.shard_map(learn, mesh=placement.mesh, in_specs=in_specs, out_specs=members, check_vma=False)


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
    host_acting: bool = True,
    actor_placement: jax.Device | jax.sharding.Sharding | None = None,
    learner_placement: jax.Device | jax.sharding.Sharding | None = None,
) -> Core:
    """Wire agent, replay and exploration schedule into S-member calls.

    ``epsilon_fn(env_step, start_e, end_e, exploration_fraction)`` and ``beta_fn(env_step,
    beta0)`` (the importance exponent of prioritised replay; default 1) read their values from
    each member's ``Hyper``; ``hyper`` is the default for every member. ``host_acting`` offers
    ``Core.host_q`` where the network supports it (``jaxdqn.host_acting.supports``).

    ``actor_placement`` holds the noise key, the packed ``Hyper`` and, for device acting, the
    acting parameters; ``learner_placement`` holds the agent and the replay and runs the update (a device, or a
    sharding of the leading member axis; both default to JAX's default device).
    """
    actor_placement = actor_placement or jax.devices()[0]
    learner_placement = learner_placement or actor_placement
    on_host = host_acting and supports(agent.network)
    # the host reads acting parameters where they are; device acting wants them on its device
    moves_acting_params = not on_host and actor_placement != learner_placement

    def init_one(key, example_obs, hyper_vector) -> TrainState:
        agent_key, noise_key, sample_key = jax.random.split(key, 3)
        agent_state = agent.init(agent_key, example_obs, Hyper.unpack(hyper_vector))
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
            noise_key=noise_key,
            sample_key=sample_key,
            pending_td=pending_td,
            hyper=hyper_vector,
            acting_params=agent_state.params,
        )

    def exploration_one(noise_key, env_step, hyper_vector):
        h = Hyper.unpack(hyper_vector)
        key, block_key = jax.random.split(noise_key)
        noise = jax.random.uniform(block_key, (noise_block, num_envs, 2))
        epsilon = epsilon_fn(env_step + jnp.arange(noise_block), h.start_e, h.end_e, h.exploration_fraction)
        return key, noise, epsilon.astype(jnp.float32)

    def greedy_one(params, obs):
        return policy.greedy_actions(agent.q_values(params, obs))

    def sample_one(replay_state, sample_key, env_step, hyper_vector):
        """``gradient_steps`` batches ``[G, B, ...]`` and the next sampling key."""
        h = Hyper.unpack(hyper_vector)
        keys = jax.random.split(sample_key, gradient_steps + 1)
        beta = beta_fn(env_step, h.beta0) if beta_fn else 1.0
        batches = jax.vmap(lambda k: replay.sample(replay_state, k, batch_size, beta, h.gamma))(keys[1:])
        return batches, keys[0]

    update_priorities = cast(Callable, replay.update_priorities)  # both set when prioritised
    sync, sync_fits = cast(Callable, replay.sync), cast(Callable, replay.sync_fits)

    def sync_all_seeds(replay_states):
        """One ``lax.cond`` for all seeds (a per-seed one under vmap would run both paths)."""
        return jax.lax.cond(
            jnp.all(jax.vmap(sync_fits)(replay_states)),
            jax.vmap(lambda r: sync(r, whole=False)),
            jax.vmap(lambda r: sync(r, whole=True)),
            replay_states,
        )

    def refresh_one(replay_state, pending: TDErrors, hyper_vector):
        alpha = Hyper.unpack(hyper_vector).alpha
        return update_priorities(replay_state, pending.index.ravel(), pending.td.ravel(), alpha)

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

    extend_all = jax.vmap(replay.extend, in_axes=(0, 0, None))

    def learn(params, agent_state, replay_states, sample_keys, pending, rows, num_rows, env_step):
        """Write the staged rows, refresh the priorities (prioritised), sample, update: one
        program, so one dispatch per update. ``agent_state`` comes without its parameters
        (donated; acting still reads ``params``)."""
        replay_states = extend_all(replay_states, rows, num_rows)
        hyper_vectors = agent_state.hyper
        if replay.prioritized:
            replay_states = jax.vmap(refresh_one)(sync_all_seeds(replay_states), pending, hyper_vectors)
        batches, sample_keys = jax.vmap(sample_one, in_axes=(0, 0, None, 0))(
            replay_states, sample_keys, env_step, hyper_vectors
        )
        agent_state, metrics, td = jax.vmap(train_one)(params, agent_state, batches)
        pending = TDErrors(index=batches.index, td=td) if replay.prioritized else None
        # the new parameters last: JAX pairs donated inputs with outputs of their shape in
        # order, so with them first the donated target parameters would become the new
        # parameters' buffer, the first moments the target's, ..., and XLA would copy each
        # ([S, P] arrays) before writing over it
        new_params = agent_state.params
        return agent_state._replace(params=None), replay_states, sample_keys, pending, metrics, new_params

    learner_sharding = (
        learner_placement
        if isinstance(learner_placement, jax.sharding.Sharding)
        else jax.sharding.SingleDeviceSharding(learner_placement)
    )
    # made where the learner lives (sharded members are made in place); ``init`` moves the
    # actor's small parts when its placement differs
    init_jit = jax.jit(
        jax.vmap(init_one, in_axes=(0, None, 0)),
        out_shardings=learner_sharding,
        compiler_options=ONE_SHOT_COMPILER_OPTIONS,
    )
    exploration_jit = jax.jit(jax.vmap(exploration_one, in_axes=(0, None, 0)), donate_argnums=0)
    add_rows_jit = jax.jit(extend_all, donate_argnums=0)
    learn_jit = jax.jit(per_shard(learn, learner_placement), donate_argnums=(1, 2, 3, 4))
    mark_jit = jax.jit(jax.vmap(replay.mark_newest_reset), donate_argnums=0)
    greedy_jit = jax.jit(jax.vmap(greedy_one))

    def init_inputs(keys, example_obs, hyper_vectors=None) -> tuple:
        if hyper_vectors is None:
            hyper_vectors = np.tile(hyper.pack(), (keys.shape[0], 1))
        return keys, np.asarray(example_obs), np.asarray(hyper_vectors, np.float32)

    def init(keys, example_obs, hyper_vectors=None) -> TrainState:
        state = init_jit(*init_inputs(keys, example_obs, hyper_vectors))
        if actor_placement == learner_placement:
            return state
        actor_fields = ("noise_key", "hyper", "acting_params") if moves_acting_params else ("noise_key", "hyper")
        return state._replace(**jax.device_put({k: getattr(state, k) for k in actor_fields}, actor_placement))

    def exploration(state: TrainState, env_step):
        noise_key, noise, epsilon = exploration_jit(state.noise_key, np.int32(env_step), state.hyper)
        return state._replace(noise_key=noise_key), noise, epsilon

    def add_rows(state: TrainState, rows: Rows, num_rows):
        return state._replace(replay=add_rows_jit(state.replay, rows, np.int32(num_rows)))

    def learn_args(state: TrainState, rows: Rows, num_rows, env_step) -> tuple:
        """``learn``'s arguments: acting goes on with the parameters while the update runs, so
        the agent state is donated without them."""
        without_params = state.agent._replace(params=None)  # type: ignore[arg-type]
        return (
            state.agent.params,
            without_params,
            state.replay,
            state.sample_key,
            state.pending_td,
            rows,
            np.int32(num_rows),
            np.int32(env_step),
        )

    pending: dict[str, concurrent.futures.Future] = {}  # programs compiling in the background

    def compile_ahead(init_args: tuple, rows: Rows, eval_obs=None) -> None:
        state = init_jit.eval_shape(*init_inputs(*init_args))  # the learner's parts are as init makes them
        learn_inputs = learn_args(state, rows, 0, 0)
        # one worker, in submission order; its thread is joined at exit, so a run that stops
        # early (an error, Ctrl-C) exits once the compilation in flight is done
        worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=COMPILE_AHEAD_PREFIX)
        pending["learn"] = worker.submit(lambda: learn_jit.lower(*learn_inputs).compile())
        if eval_obs is not None:
            pending["greedy"] = worker.submit(lambda: greedy_jit.lower(state.agent.params, eval_obs).compile())
        worker.shutdown(wait=False)

    @functools.partial(after_compiled, pending=pending, name="learn")
    def train_step(state: TrainState, rows: Rows, num_rows, env_step):
        params = state.agent.params  # the acting parameters from now on
        agent_state, replay_state, sample_key, pending_td, metrics, new_params = learn_jit(
            *learn_args(state, rows, num_rows, env_step)
        )
        acting_params = jax.device_put(params, actor_placement) if moves_acting_params else params
        return state._replace(
            agent=agent_state._replace(params=new_params),
            replay=replay_state,
            sample_key=sample_key,
            pending_td=pending_td,
            acting_params=acting_params,
        ), metrics

    return Core(
        init=init,
        exploration=exploration,
        add_rows=add_rows,
        train_step=train_step,
        mark_newest_reset=lambda state: state._replace(replay=mark_jit(state.replay)),
        greedy_actions=after_compiled(greedy_jit, pending, "greedy"),
        host_q=functools.partial(HostQ, agent.network, agent.params_tree) if on_host else None,
        noise_block=noise_block,
        compile_ahead=compile_ahead,
    )
