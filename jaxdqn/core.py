"""The deep agents' programs (with ``jaxdqn.tabular.programs``, the only modules that jit): the
per-member functions of ``jaxdqn.members`` vmapped over a leading member axis ``S``, placed on
devices and compiled.

Step cycle (``jaxdqn.host.loop``): the host acts, steps the envs and stages each completed replay
row in numpy; every ``train_freq`` steps ``train_step`` writes the staged rows, samples and updates
in one program, dispatched asynchronously while the host goes on stepping. So the only device work
per env step is acting itself, and networks with a numpy forward act in numpy
(``jaxdqn.agent.host_forward``): no jitted call at all per env step (a jitted act with its replay writes
costs more than the env step itself). Other networks compute their Q-values with ``q_values`` on
the actor device. Either way the actor (``jaxdqn.actors``, ``Core.actor``) turns them and its
noise block into actions on the host, so only the observations cross per step, and acting uses
``TrainState.acting_params``, the parameters from before the latest update (one update old), so
acting never waits for the update in flight; with an ``actor_placement`` and a
``learner_placement`` on two devices (two CPU devices on a 2-core machine) the update then runs on
one core while the host acts on the other. A placement may also be a ``NamedSharding`` of the
member axis over a mesh of devices: every state leaf then lives sharded across them and the
jitted calls run SPMD, with the same per-member results. The actor's randomness comes in blocks:
``exploration`` draws the uniforms and scheduled values of the next ``noise_block`` steps in one
call, because a per-step program that contains device RNG costs several times more than one that
only reads an array. XLA:CPU's dispatch of an update waits while the previous update still runs
(a many-seed update outlasts its ``train_freq`` vector steps on the host), so with many seeds the
update's own compute sets the pace; acting and env stepping overlap it all the same.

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
the main thread compiles ``init`` and the first noise block and steps the first envs.
"""

from __future__ import annotations

import concurrent.futures
import functools
from collections.abc import Callable
from typing import Any, NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxdqn import members
from jaxdqn.actors import Actor
from jaxdqn.agent.agent import Agent, QFunction
from jaxdqn.agent.host_forward import HostQ, supports
from jaxdqn.kernels import threefry
from jaxdqn.members import MemberSpec, TrainState
from jaxdqn.replay.buffer import Replay
from jaxdqn.replay.state import Rows
from jaxdqn.types import TDErrors

threefry.unroll_on_cpu()  # the same random bits, without a loop per draw (jaxdqn.kernels.threefry)

# For programs that run once (``init``): unoptimised code generation compiles several times
# faster, and a program that runs once gains nothing from optimisation.
ONE_SHOT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
# The name of the vmap axis over members in ``learn``: the update reduces over it to skip the
# target sync between syncs (``jaxdqn.agent.agent.update``'s ``member_axis``).
MEMBER_AXIS = "members"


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

    - ``init(keys [S], example_obs [*obs_shape], member_values=None) -> TrainState``;
      ``member_values`` (state path -> ``[S]`` values, ``jaxdqn.state_paths``) gives members
      their own hyperparameters, written over the values the pieces were built with
    - ``exploration(state, env_step) -> (state, noise [S, K, E, W], values [S, K],
      network_noise [S, K, E, D] | None)``: the actor's uniforms, each member's scheduled value
      (epsilon) and the noise of a noisy network for the ``K = noise_block`` vector steps from
      ``env_step`` on (``jaxdqn.actors``)
    - ``add_rows(state, rows: Rows [S, F, E, ...], num_rows) -> state``: writes the first
      ``num_rows`` staged steps into the replay
    - ``train_step(state, rows, num_rows, env_step, log_metrics=True) -> (state, metrics {name:
      [S]})``: writes the staged rows, refreshes the priorities from the previous update
      (prioritised replay), samples ``gradient_steps`` batches and dispatches the update; the
      pre-update parameters become ``acting_params``. ``env_step`` (vector steps acted) drives
      the beta schedule; without ``log_metrics`` the metrics' ``grad_norm`` is 0, not computed.
    - ``mark_newest_reset(state) -> state``: every env's newest row becomes a RESET row
    - ``greedy_actions(params [S, ...], obs [S,N,...]) -> [S,N] int32``: argmax of Q, where
      ``params`` live (evaluation passes the learner's)
    - ``q_values(params [S, ...], obs [S,N,...], network_noise [S,N,D] | None) -> [S,N,A]``: Q where
      ``params`` live (device acting passes ``state.acting_params`` and the block's noise)
    - ``actor``: the ``jaxdqn.actors.Actor`` that acts on the Q-values and the noise blocks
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
    q_values: Callable
    host_q: Callable | None
    actor: Actor
    noise_block: int
    compile_ahead: Callable


# the thread that compiles ahead (``Core.compile_ahead``): the one worker of an executor named
# so, whose log records carry its name
COMPILE_AHEAD_PREFIX = "jaxdqn-compile-ahead"
COMPILE_AHEAD_THREAD = f"{COMPILE_AHEAD_PREFIX}_0"


def per_shard(learn: Callable, placement) -> Callable:
    """``learn`` run by each device on its own members where ``placement`` shards the member
    axis (``jax.shard_map``), else ``learn`` itself.

    Members never communicate, so this changes no result; it keeps the replay's CPU kernels
    (``jaxdqn.kernels``) on local arrays, where XLA, which cannot partition a custom call, would
    gather every member's buffer onto each device around each kernel. The last three arguments
    (row count, env step and ``log_metrics``) are the same for all members.
    """
    if not isinstance(placement, jax.sharding.NamedSharding):
        return learn
    members_spec, shared = placement.spec, jax.sharding.PartitionSpec()
    in_specs = (members_spec,) * 7 + (shared, shared, shared)
    return jax.shard_map(learn, mesh=placement.mesh, in_specs=in_specs, out_specs=members_spec, check_vma=False)


def sync_all_members(replay: Replay, replay_states):
    """The priorities of every member's new rows (``Replay.sync``), with one ``lax.cond`` for all
    members: a per-member one under vmap would run both paths."""
    sync, sync_fits = cast(Callable, replay.sync), cast(Callable, replay.sync_fits)
    return jax.lax.cond(
        jnp.all(jax.vmap(sync_fits)(replay_states)),
        jax.vmap(lambda r: sync(r, whole=False)),
        jax.vmap(lambda r: sync(r, whole=True)),
        replay_states,
    )


def learn(
    spec: MemberSpec,
    params,
    agent_state,
    replay_states,
    sample_keys,
    pending,
    replay_hyper,
    rows,
    num_rows,
    env_step,
    log_metrics,
):
    """All members' update as one program, so one dispatch per update: write the staged rows,
    refresh the priorities (prioritised), sample, update. ``agent_state`` comes without its
    parameters (donated; acting still reads ``params``); ``replay_hyper``: each member's
    ``TrainState.replay_hyper``; ``log_metrics`` (one flag for all members, so its
    ``lax.cond`` stays one): whether the update computes ``grad_norm``."""
    replay_states = jax.vmap(spec.replay.extend, in_axes=(0, 0, None))(replay_states, rows, num_rows)
    if spec.replay.prioritized:
        refresh = functools.partial(members.refresh_member, spec)
        replay_states = jax.vmap(refresh)(sync_all_members(spec.replay, replay_states), pending, replay_hyper)
    batches, sample_keys = jax.vmap(functools.partial(members.sample_member, spec), in_axes=(0, 0, None, 0))(
        replay_states, sample_keys, env_step, replay_hyper
    )
    train = functools.partial(members.train_member, spec, member_axis=MEMBER_AXIS)
    agent_state, metrics, priority = jax.vmap(train, (0, 0, 0, None), axis_name=MEMBER_AXIS)(
        params, agent_state, batches, log_metrics
    )
    pending = TDErrors(index=batches.index, td=priority) if spec.replay.prioritized else None
    # the new parameters last: JAX pairs donated inputs with outputs of their shape in order, so
    # with them first the donated target parameters would become the new parameters' buffer, the
    # first moments the target's, ..., and XLA would copy each (every leaf of them) before writing
    # over it
    new_params = agent_state.params
    return agent_state._replace(params=None), replay_states, sample_keys, pending, metrics, new_params


def learn_args(state: TrainState, rows: Rows, num_rows, env_step, log_metrics: bool = True) -> tuple:
    """``learn``'s arguments: acting goes on with the parameters while the update runs, so the
    agent state is donated without them."""
    without_params = state.agent._replace(params=None)
    return (
        state.agent.params,
        without_params,
        state.replay,
        state.sample_key,
        state.pending_td,
        state.replay_hyper,
        rows,
        np.int32(num_rows),
        np.int32(env_step),
        np.bool_(log_metrics),
    )


class AheadOfTime:
    """Programs compiling in a background thread (``Core.compile_ahead``): ``submit({name:
    compile})`` queues them on one worker (in order; its thread is joined at exit, so a run that
    stops early exits once the compilation in flight is done), and a function wrapped by
    ``first_waits(fn, name)`` waits for its program on its first call and raises what compiling
    it raised."""

    def __init__(self):
        self.pending: dict[str, concurrent.futures.Future] = {}

    def submit(self, jobs: dict[str, Callable]) -> None:
        worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=COMPILE_AHEAD_PREFIX)
        for name, job in jobs.items():
            self.pending[name] = worker.submit(job)
        worker.shutdown(wait=False)

    def first_waits(self, fn: Callable, name: str) -> Callable:
        pending = self.pending

        @functools.wraps(fn)
        def call(*args):
            if name in pending:
                pending.pop(name).result()
            return fn(*args)

        return call


class Programs(NamedTuple):
    """The jitted, member-batched programs of ``make_core`` (see ``compile_programs``): each a
    ``jax.jit`` wrapper, so it can also be lowered or shape-evaluated ahead of its first call."""

    init: Any
    exploration: Any
    add_rows: Any
    learn: Any
    mark_newest_reset: Any
    greedy: Any
    q_values: Any


def greedy_program(q_values: QFunction):
    """``greedy(params [S, ...], obs [S, N, ...]) -> [S, N]`` int32 (``params``: the members'
    parameter trees, each leaf with a leading member axis): each member's argmax of Q
    (noisy layers at their mean weights), jitted. The one program evaluation needs: it is built
    from the network's ``QFunction`` alone (``jaxdqn.agent.QFunction(network)``), so a run whose
    learner or sampler this process cannot build still evaluates."""
    return jax.jit(jax.vmap(functools.partial(members.greedy_member, q_values)))


def compile_programs(spec: MemberSpec, learner_placement) -> Programs:
    """``members``' functions vmapped over the member axis and jitted, with the donations that
    keep the replay and the learner state from being copied: ``init`` makes the state where the
    learner lives (sharded members in place), once, with unoptimised code generation."""
    learner_sharding = (
        learner_placement
        if isinstance(learner_placement, jax.sharding.Sharding)
        else jax.sharding.SingleDeviceSharding(learner_placement)
    )
    extend_all = jax.vmap(spec.replay.extend, in_axes=(0, 0, None))
    return Programs(
        init=jax.jit(
            jax.vmap(functools.partial(members.init_member, spec), in_axes=(0, None, 0)),
            out_shardings=learner_sharding,
            compiler_options=ONE_SHOT_COMPILER_OPTIONS,
        ),
        exploration=jax.jit(
            jax.vmap(functools.partial(members.exploration_member, spec), in_axes=(0, None, 0)), donate_argnums=0
        ),
        add_rows=jax.jit(extend_all, donate_argnums=0),
        learn=jax.jit(per_shard(functools.partial(learn, spec), learner_placement), donate_argnums=(1, 2, 3, 4)),
        mark_newest_reset=jax.jit(jax.vmap(spec.replay.mark_newest_reset), donate_argnums=0),
        greedy=greedy_program(spec.agent.q_values),
        q_values=jax.jit(jax.vmap(functools.partial(members.q_values_member, spec))),
    )


def check_network_noise(agent: Agent, example_obs: np.ndarray, sized: int) -> None:
    """Raise ``ValueError`` unless the acting noise ``make_core`` sized (``sized`` factors per env
    and step) is what the network draws for ``example_obs``."""
    needed = agent.q_values.noise_size(example_obs.shape, example_obs.dtype)
    if needed != sized:
        raise ValueError(
            f"the network draws noise of size {needed} for observations of shape {example_obs.shape}, "
            f"but make_core sized its acting noise for {sized}: pass example_obs= to make_core."
        )


class Placement(NamedTuple):
    """Where a core's state lives: ``actor`` (a device or sharding) holds the noise key, the
    actor's values and, for device acting, the acting parameters; ``learner`` holds the agent and
    the replay and runs the update. ``moves_acting_params``: device acting on another device than
    the learner's, so each update's acting parameters are copied there (host acting reads them
    where they are)."""

    actor: Any
    learner: Any
    moves_acting_params: bool

    def place(self, state: TrainState) -> TrainState:
        """``state`` as ``init`` made it on the learner, its actor's fields moved to the actor."""
        if self.actor == self.learner:
            return state
        actor_fields = ("noise_key", "actor_hyper") + (("acting_params",) if self.moves_acting_params else ())
        return state._replace(**jax.device_put({k: getattr(state, k) for k in actor_fields}, self.actor))

    def acting(self, params):
        """The acting parameters where acting reads them."""
        return jax.device_put(params, self.actor) if self.moves_acting_params else params


def init_inputs(keys, example_obs, member_values=None) -> tuple:
    """``Programs.init``'s arguments: the keys, the observation as an array, and the member values
    keyed by path tuples, float32."""
    values = {tuple(path): np.asarray(value, np.float32) for path, value in (member_values or {}).items()}
    return keys, np.asarray(example_obs), values


def train_step(
    jitted: Programs, placement: Placement, state: TrainState, rows: Rows, num_rows, env_step, log_metrics=True
):
    """``Core.train_step``: the learn program on ``state``'s leaves; the parameters from before
    the update become the acting parameters (the host acts on them while the update runs)."""
    params = state.agent.params
    agent_state, replay_state, sample_key, pending_td, metrics, new_params = jitted.learn(
        *learn_args(state, rows, num_rows, env_step, log_metrics)
    )
    return state._replace(
        agent=agent_state._replace(params=new_params),
        replay=replay_state,
        sample_key=sample_key,
        pending_td=pending_td,
        acting_params=placement.acting(params),
    ), metrics


# Sharding the members over the two CPU devices runs their update on both cores: it pays from
# 8 members of the cartpole preset on; at 4 the update is too small to pay for the split.
SHARD_MIN_MEMBERS = 8


def placements(num_members: int, acts_on_host: bool = False):
    """Where the actor and learner states live. On one CPU split into two JAX devices (``jaxdqn
    train`` splits it so): with host acting and an even ``num_members >= SHARD_MIN_MEMBERS``, the
    members sharded over both devices (the host needs no device to act, so the update gets both
    cores); otherwise the actor on the first and the learner on the second, so that device acting
    never queues behind the update. With more devices, or two or more accelerators, both sharded
    over all devices along the member axis (``num_members`` must divide evenly); else the default
    device."""
    devices = jax.local_devices()  # this process's, in a multi-host run
    if len(devices) < 2:
        return devices[0], devices[0]
    if devices[0].platform == "cpu" and len(devices) == 2:
        if not (acts_on_host and num_members % 2 == 0 and num_members >= SHARD_MIN_MEMBERS):
            return devices[0], devices[1]
    elif num_members % len(devices):
        raise ValueError(
            f"num_members={num_members} (settings x num_seeds) cannot be sharded evenly over {len(devices)} devices; "
            f"use a multiple of {len(devices)} members."
        )
    sharding = NamedSharding(Mesh(np.array(devices), ("members",)), PartitionSpec("members"))
    return sharding, sharding


def make_core(
    *,
    agent: Agent,
    replay: Replay,
    actor: Actor,
    num_envs: int,
    batch_size: int,
    gradient_steps: int = 1,
    noise_block: int = 256,
    beta_fn: Callable | None = None,
    host_acting: bool = True,
    actor_placement: jax.Device | jax.sharding.Sharding | None = None,
    learner_placement: jax.Device | jax.sharding.Sharding | None = None,
    example_obs=None,
) -> Core:
    """Wire agent, replay and actor into S-member calls (``members``' functions, vmapped).

    ``actor`` (``jaxdqn.actors``, e.g. ``epsilon_greedy(epsilon_fn)``) and ``beta_fn(env_step,
    beta0)`` (the importance exponent of prioritised replay; default 1) read their values from
    each member's state (``TrainState.actor_hyper``, ``replay_hyper``), as the agent and its
    learner read theirs. ``host_acting`` offers ``Core.host_q`` where the network supports it
    (``jaxdqn.agent.host_forward.supports``).

    ``actor_placement`` holds the noise key, the actor's values and, for device acting, the
    acting parameters; ``learner_placement`` holds the agent and the replay and runs the update
    (a device, or a sharding of the leading member axis; both default to JAX's default device).

    ``example_obs`` (one observation ``[*obs_shape]``, an array or ``jax.ShapeDtypeStruct``) sizes
    the acting noise of a network with noisy layers, which depends on the observation's shape; a
    noisy network needs it (``init`` says so otherwise).
    """
    network_noise = 0 if example_obs is None else agent.q_values.noise_size(example_obs.shape, example_obs.dtype)
    spec = MemberSpec(agent, replay, actor, num_envs, batch_size, gradient_steps, noise_block, beta_fn, network_noise)
    actor_placement = actor_placement or jax.devices()[0]
    learner_placement = learner_placement or actor_placement
    on_host = host_acting and supports(agent.network)
    placement = Placement(actor_placement, learner_placement, not on_host and actor_placement != learner_placement)
    jitted = compile_programs(spec, learner_placement)

    def init(keys, example_obs, member_values=None) -> TrainState:
        check_network_noise(agent, np.asarray(example_obs), network_noise)
        return placement.place(jitted.init(*init_inputs(keys, example_obs, member_values)))

    def exploration(state: TrainState, env_step):
        noise_key, noise, values, block_noise = jitted.exploration(
            state.noise_key, np.int32(env_step), state.actor_hyper
        )
        return state._replace(noise_key=noise_key), noise, values, block_noise

    ahead = AheadOfTime()

    def compile_ahead(init_args: tuple, rows: Rows, eval_obs=None) -> None:
        state = jitted.init.eval_shape(*init_inputs(*init_args))  # the learner's parts are as init makes them
        learn_inputs = learn_args(state, rows, 0, 0)
        jobs = {"learn": lambda: jitted.learn.lower(*learn_inputs).compile()}
        if eval_obs is not None:
            jobs["greedy"] = lambda: jitted.greedy.lower(state.agent.params, eval_obs).compile()
        ahead.submit(jobs)

    return Core(
        init=init,
        exploration=exploration,
        add_rows=lambda state, rows, num_rows: state._replace(
            replay=jitted.add_rows(state.replay, rows, np.int32(num_rows))
        ),
        train_step=ahead.first_waits(functools.partial(train_step, jitted, placement), "learn"),
        mark_newest_reset=lambda state: state._replace(replay=jitted.mark_newest_reset(state.replay)),
        greedy_actions=ahead.first_waits(jitted.greedy, "greedy"),
        q_values=jitted.q_values,
        host_q=functools.partial(HostQ, agent.network, noise_tree=agent.q_values.noise_tree) if on_host else None,
        actor=actor,
        noise_block=noise_block,
        compile_ahead=compile_ahead,
    )
