"""The host training loop as a generator over S seeds x E envs.

Per vector step: act (``Acting``: the actor's choice from its noise block and the Q-values,
computed in numpy on a host copy of the acting parameters where the network has a numpy forward,
else by one jitted ``q_values`` whose result is the only round trip, and not at all where the
block already decides every env's action), dispatch the update asynchronously
when due, step the envs on the host while XLA computes, and stage the step's completed replay
row in numpy (``RowStage``). The staged rows reach the device inside the next ``train_step``
(or one ``add_rows`` when the stage fills up before learning starts, and before a checkpoint),
so writing the replay costs one call per update instead of one per step; when the rows are
written changes no result, since sampling only ever follows a write of all staged rows.
Training metrics (whatever the agent's update and its learner return) stay on device and are
fetched every ``log_every`` steps, each checked for NaN/Inf, and logged with the actor's scheduled
value under its name (``epsilon``); episode
statistics are kept in numpy. The rewards the replay stores are the env's after the run's reward
processors (``jaxdqn.host.processors``: ``EnvConfig``'s transform, the count-based bonus), and
each write's rewards go into the statistics the red-flag checks read. The loop reads what it
needs of the configuration as ``LoopSettings``, not the ``TrainConfig``. The generator yields a
``Progress`` at every log or evaluation, so callers decide what to print or write
(``training.run`` hands each to its trackers, ``jaxdqn.host.trackers``); at a checkpoint period
it also hands over the ``LoopState`` (iteration, pending outcome, running episodes, counters) to
save.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxdqn.core import Core
from jaxdqn.host.envs import HostEnvs
from jaxdqn.host.faults import NonFiniteError
from jaxdqn.host.processors import EPISODE_SUMS, RewardProcessors
from jaxdqn.host.rewards import RewardStats
from jaxdqn.members import TrainState
from jaxdqn.replay.ring import pack_info
from jaxdqn.replay.state import Rows

EVAL_STREAM = 0xE7A1  # mixed into each seed's evaluation generator, apart from its other streams
EVAL_BLOCK = 256  # evaluation steps of random draws made at once
# LoopState fields that checkpoints of earlier versions saved under another name
RENAMED_FIELDS = {"epsilon": "scheduled"}
# LoopState fields that checkpoints of earlier versions lack (the field's default applies)
ADDED_FIELDS = frozenset(
    {
        "network_noise",
        "count_codes",
        "count_visits",
        "episode_intrinsic",
        "reward_stats",
        "reward_normalizer",
        "episode_stored",
    }
)


@dataclasses.dataclass
class LoopState:
    """The host side of a run between two vector steps: with the ``TrainState`` (and the envs'
    own state) it is everything a resumed run needs to continue exactly."""

    iteration: int  # vector steps done
    num_evals: int  # evaluations done (each one seeds its eval envs anew)
    obs: np.ndarray  # [S, E, ...] the observation to act on next
    episode_return: np.ndarray  # [S, E] float64 return of the running episodes so far
    episode_length: np.ndarray  # [S, E] int64
    resetting: np.ndarray  # [S, E] bool: the next step is a NEXT_STEP reset step
    noise: np.ndarray | None  # [S, K, E, W] float32 the actor's uniforms of the current block
    scheduled: np.ndarray | None  # [S, K] float32 the actor's scheduled values (epsilon) of the block
    metrics: dict | None  # the latest update's metrics {name: [S]} (device arrays until fetched)
    network_noise: np.ndarray | None = None  # [S, K, E, D] float32 a noisy network's noise of the block
    # count-based exploration (``jaxdqn.host.counts``), else None: the visit tables as arrays
    # (``StateCounts.to_arrays``, refreshed at each checkpoint) and the bonus of the running episodes
    count_codes: np.ndarray | None = None  # [S, N] uint64
    count_visits: np.ndarray | None = None  # [S, N] int64
    episode_intrinsic: np.ndarray | None = None  # [S, E] float64
    # the stored rewards' min, max, sum of squares and count so far (``rewards.RewardStats``;
    # what the red-flag checks know of the rewards)
    reward_stats: np.ndarray | None = None  # [S, 4] float64
    # with a reward transform (``EnvConfig``): its state (``RewardTransform.state``) and the
    # stored return of the running episodes
    reward_normalizer: np.ndarray | None = None  # [S, E + 3] float64
    episode_stored: np.ndarray | None = None  # [S, E] float64

    @classmethod
    def begin(cls, obs: np.ndarray, iteration: int = 0, num_evals: int = 0) -> LoopState:
        """Fresh episodes from ``obs [S, E, ...]`` (a reset's observation)."""
        shape = obs.shape[:2]
        return cls(
            iteration=iteration,
            num_evals=num_evals,
            obs=obs,
            episode_return=np.zeros(shape),
            episode_length=np.zeros(shape, np.int64),
            resetting=np.zeros(shape, bool),
            noise=None,
            scheduled=None,
            metrics=None,
            network_noise=None,
        )

    def to_tree(self) -> dict:
        """A numpy copy for a checkpoint (counters as 0-d int64 arrays)."""
        tree = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return jax.tree.map(lambda x: np.array(jax.device_get(x)), tree)

    @classmethod
    def from_tree(cls, tree: dict) -> LoopState:
        """From ``to_tree``'s layout, or an earlier version's (``RENAMED_FIELDS``, ``ADDED_FIELDS``)."""
        tree = {RENAMED_FIELDS.get(name, name): value for name, value in tree.items()}
        return cls(**{**tree, "iteration": int(tree["iteration"]), "num_evals": int(tree["num_evals"])})


class RowStage:
    """Completed replay rows of up to ``capacity`` vector steps, in numpy, until they are written.

    ``put`` copies one step's row in (plain slice assignments, as this runs every env step);
    ``take`` packs the action, reward and flags of the staged steps into ``Rows.info`` once,
    hands the rows over with their count and starts a fresh observation array, so a write still
    reading the old one (JAX may read host memory without a copy, after the call has returned)
    never sees it change.
    """

    def __init__(self, num_members: int, capacity: int, num_envs: int, obs_shape: tuple, obs_dtype):
        shape = (num_members, capacity, num_envs)
        self.capacity = capacity
        self.new_obs = lambda: np.empty((*shape, *obs_shape), obs_dtype)
        self.obs = self.new_obs()
        self.action, self.reward = np.zeros(shape, np.int32), np.zeros(shape, np.float32)
        self.terminated, self.truncated, self.reset = (np.zeros(shape, bool) for _ in range(3))
        self.count = 0

    @property
    def full(self) -> bool:
        return self.count == self.capacity

    def put(self, obs, action, reward, terminated, truncated, reset) -> None:
        """One vector step's row, each ``[S, E, ...]``."""
        for staged, value in zip(
            (self.obs, self.action, self.reward, self.terminated, self.truncated, self.reset),
            (obs, action, reward, terminated, truncated, reset),
            strict=True,
        ):
            staged[:, self.count] = value
        self.count += 1

    def rows(self) -> Rows:
        """The staged arrays as ``Rows`` (action, reward and flags packed into ``info``)."""
        return Rows(self.obs, pack_info(self.action, self.reward, self.terminated, self.truncated, self.reset))

    def spec(self) -> Rows:
        """The shapes and dtypes of the ``Rows`` that ``take`` hands over."""
        return jax.tree.map(lambda staged: jax.ShapeDtypeStruct(staged.shape, staged.dtype), self.rows())

    def take(self) -> tuple[Rows, int]:
        rows, count = self.rows(), self.count
        self.obs, self.count = self.new_obs(), 0
        return rows, count


def stage_capacity(train_freq: int, num_envs: int, replay_capacity: int) -> int:
    """Vector steps a stage holds: one more than the most that fall between two updates, so
    while learning the stage is written by ``train_step`` alone; at most the replay's capacity,
    which one write cannot exceed (a smaller stage is written whenever it fills up)."""
    return min(-(-train_freq // num_envs) + 1, replay_capacity)


class LoopSettings(NamedTuple):
    """What the loop reads of a run's configuration (``jaxdqn.host.training.loop_settings`` makes
    it from a ``TrainConfig``). Steps count env steps per seed; ``seed`` seeds the evaluations."""

    total_steps: int
    num_envs: int
    seed: int
    learning_starts: int
    train_freq: int
    log_every: int
    eval_every: int  # 0: only the final evaluation
    eval_epsilon: float
    checkpoint_every: int  # 0: only at the end
    replay_capacity: int


def run_stage(settings: LoopSettings, envs: HostEnvs) -> RowStage:
    """The stage that the loop fills with the rows of ``envs``."""
    capacity = stage_capacity(settings.train_freq, settings.num_envs, settings.replay_capacity)
    return RowStage(envs.shape[0], capacity, settings.num_envs, envs.obs_shape, envs.obs_dtype)


class Acting:
    """Step ``k``'s actions of every member from the actor's block (``jaxdqn.actors``): the plan
    is made once per block of ``K`` steps, and Q-values are computed only at steps where some env
    needs them, in numpy on a host copy of the acting parameters where the network has a numpy
    forward (``jaxdqn.agent.host_forward``), else by one jitted call on the actor's device whose result
    is the only round trip."""

    def __init__(self, core: Core, state: TrainState, example_obs: np.ndarray, num_actions: int):
        self.core, self.num_actions, self.choose = core, num_actions, core.actor.choose
        self.host_q = core.host_q(example_obs) if core.host_q else None
        self.plan: Any = None
        self.needs_q = np.ones(0, bool)  # [K], set by new_block
        self.network_noise: np.ndarray | None = None  # [K, S, E, D], set by new_block
        self.bind(state)

    def bind(self, state: TrainState) -> None:
        """Act with ``state.acting_params`` from now on (host acting reads each device's block of
        members in place)."""
        if self.host_q:
            self.host_q.bind(state.acting_params)

    def new_block(self, noise: np.ndarray, scheduled: np.ndarray, network_noise: np.ndarray | None = None) -> None:
        """``noise [S, K, E, W]``, ``scheduled [S, K]`` and ``network_noise [S, K, E, D]`` (a
        noisy network's, else ``None``) as ``Core.exploration`` gives them."""
        self.plan = self.core.actor.prepare(noise, scheduled, self.num_actions, np)
        self.needs_q = self.core.actor.needs_q(self.plan)
        # step first, each step's [S, E, D] contiguous
        self.network_noise = None if network_noise is None else np.ascontiguousarray(np.moveaxis(network_noise, 1, 0))

    def actions(self, state: TrainState, obs: np.ndarray, k: int) -> np.ndarray:
        """``[S, E]`` actions for ``obs [S, E, ...]`` at step ``k`` of the block."""
        if not self.needs_q[k]:
            return self.choose(self.plan, k, None, np)
        noise = None if self.network_noise is None else self.network_noise[k]
        if self.host_q:
            return self.choose(self.plan, k, self.host_q.forward(obs, noise), np)
        return self.choose(self.plan, k, np.asarray(self.core.q_values(state.acting_params, obs, noise)), np)


class Progress(NamedTuple):
    step: int  # env steps per seed done
    rows: list  # metric rows (dicts with "step" and "seed") since the last Progress
    state: TrainState
    checkpoint: LoopState | None  # the loop's state when a checkpoint is due here, else None
    reward_stats: np.ndarray | None = None  # [S, 4] the stored rewards' statistics so far (LoopState's)


def crossings(before: int, after: int, period: int) -> int:
    """How many multiples of ``period`` lie in ``(before, after]``."""
    return after // period - before // period


def metrics_logged(before: int, step: int, num_envs: int, train_freq: int, log_every: int) -> bool:
    """Whether the metrics of the last update in the vector step ``(before, step]`` are logged:
    a log row falls in this step, or in the steps before the next update (at the next multiple
    of ``train_freq``), which would otherwise replace them."""
    next_update = (step // train_freq + 1) * train_freq
    return crossings(before, (next_update - 1) // num_envs * num_envs, log_every) > 0


def check_finite(name: str, values: np.ndarray, step: int) -> None:
    """Raise ``NonFiniteError`` naming the first seed whose ``values [S, ...]`` hold NaN/Inf."""
    if np.isfinite(values).all():  # the per-step fast path
        return
    finite = np.isfinite(values).reshape(values.shape[0], -1).all(axis=1)
    if not finite.all():
        seed = int(np.flatnonzero(~finite)[0])
        raise NonFiniteError(f"non-finite {name} at env step {step} in seed {seed}; the run was stopped.")


def check_td_errors(nonfinite: np.ndarray, step: int) -> None:
    """Raise ``NonFiniteError`` naming the first seed whose updates since the last fetch met
    NaN/Inf TD errors (``nonfinite [S]`` counts; the replay kept them out of its priorities)."""
    if nonfinite.any():
        seed = int(np.flatnonzero(nonfinite)[0])
        raise NonFiniteError(
            f"{int(nonfinite[seed])} non-finite TD errors in the update before env step {step} "
            f"in seed {seed} (kept out of the replay priorities); the run was stopped."
        )


def check_metrics(metrics: dict[str, np.ndarray], step: int) -> None:
    """Raise ``NonFiniteError`` for whichever metrics the agent returned ``{name: [S]}`` hold
    NaN/Inf, or for a positive ``td_nonfinite`` count (the core's, checked first: it names the
    cause)."""
    if "td_nonfinite" in metrics:
        check_td_errors(metrics["td_nonfinite"], step)
    for name, values in metrics.items():
        if name != "td_nonfinite":
            check_finite(f"training {name}", values, step)


def evaluation_noise(envs: HostEnvs, epsilon: float, seed: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Per evaluation step, ``explore [M, E]`` (each True w.p. ``epsilon``) and uniform actions
    ``[M, E]``: row ``m`` from its own generator ``[seed, row_seeds[m], EVAL_STREAM]``, drawn
    ``EVAL_BLOCK`` steps at a time, so the Python loop over rows runs once per block."""
    generators = [np.random.default_rng([seed, int(row_seed), EVAL_STREAM]) for row_seed in envs.row_seeds]
    block = (EVAL_BLOCK, envs.shape[1])
    while True:
        explore = np.stack([rng.uniform(size=block) < epsilon for rng in generators], axis=1)
        random_actions = np.stack([rng.integers(0, envs.num_actions, block) for rng in generators], axis=1)
        yield from zip(explore, random_actions)


def evaluate(
    greedy_actions: Callable, params, envs: HostEnvs, epsilon: float, seed: int, max_steps: int | None = None
) -> np.ndarray:
    """One episode in each of the E eval envs of every seed -> returns ``[S, E]``.

    Greedy actions come from ``greedy_actions(params [S, ...], obs [S, E, ...]) -> [S, E]``; with
    ``epsilon > 0`` each is replaced w.p. epsilon by a uniform action, drawn from one numpy
    generator per row seeded by ``[seed, its seed, EVAL_STREAM]`` (``evaluation_noise``): a
    seed's episodes are then the same whichever seeds run beside it (a run in parts, a sweep's
    settings). ``max_steps``: episodes still running after that many steps count with the
    return they have (for envs without a time limit, whose greedy policy may never end one).
    """
    noise = evaluation_noise(envs, epsilon, seed) if epsilon > 0 else None
    obs = envs.reset(seed=seed)
    returns = np.zeros(envs.shape)
    finished = np.zeros(envs.shape, bool)
    steps = 0
    while not finished.all() and (max_steps is None or steps < max_steps):
        steps += 1
        actions = np.asarray(greedy_actions(params, obs))
        if noise is not None:
            explore, random_actions = next(noise)
            actions = np.where(explore, random_actions, actions)
        obs, reward, terminated, truncated = envs.step(actions)
        returns += np.where(finished, 0.0, reward)
        finished |= terminated | truncated
    return returns


def finished_episodes(host: LoopState, reward, terminated, truncated, step: int, sums=None) -> list[dict]:
    """Add one vector step's ``reward [S, E]`` to the running episodes (not to reset steps), and
    each of ``sums`` (row key -> ``[S, E]``, the reward processors' ``report``) to its own
    running sum (``EPISODE_SUMS``), and return a row for each episode it ended, with every sum
    under its key; those episodes start afresh."""
    live = ~host.resetting
    np.add(host.episode_return, reward, out=host.episode_return, where=live)
    running: dict[str, np.ndarray] = {}
    if sums:  # most runs have none: this runs every env step
        running = {key: getattr(host, EPISODE_SUMS[key]) for key in sums}
        for key, value in sums.items():
            np.add(running[key], value, out=running[key], where=live)
    host.episode_length += live
    host.resetting = terminated | truncated
    if not host.resetting.any():
        return []
    rows = []
    for s, e in zip(*np.nonzero(host.resetting)):
        row = {
            "step": step,
            "seed": int(s),
            "episodic_return": float(host.episode_return[s, e]),
            "episodic_length": int(host.episode_length[s, e]),
        }
        for key, total in running.items():
            row[key] = float(total[s, e])
        rows.append(row)
    host.episode_return[host.resetting], host.episode_length[host.resetting] = 0.0, 0
    for total in running.values():
        total[host.resetting] = 0.0
    return rows


def metric_rows(host: LoopState, value_name: str, step: int, k: int) -> list[dict]:
    """One row per member of the latest update's metrics (fetched and checked now) and the
    actor's scheduled value at step ``k`` of the block."""
    fetched = jax.tree.map(np.asarray, host.metrics)
    check_metrics(fetched, step)
    if value_name in fetched:
        raise ValueError(f"the learner's metric {value_name!r} has the name of the actor's scheduled value.")
    values = np.asarray(host.scheduled)[:, k]
    return [
        {"step": step, "seed": s, value_name: float(value), **{n: float(v[s]) for n, v in fetched.items()}}
        for s, value in enumerate(values)
    ]


def next_block(core: Core, state: TrainState, host: LoopState, acting: Acting, env_step: int) -> TrainState:
    """Draw the actor's noise block of the ``noise_block`` vector steps from ``env_step`` on into
    ``host`` (a checkpoint holds it) and hand it to ``acting``."""
    state, noise, scheduled, network_noise = core.exploration(state, env_step)
    host.noise, host.scheduled = np.asarray(noise), np.asarray(scheduled)
    host.network_noise = None if network_noise is None else np.asarray(network_noise)
    acting.new_block(host.noise, host.scheduled, host.network_noise)
    return state


def evaluation_rows(
    settings: LoopSettings, core: Core, state: TrainState, eval_envs: HostEnvs, host: LoopState, step: int
) -> list[dict]:
    """One row per member of a greedy evaluation of the learner's parameters (each evaluation
    seeds its envs anew, from the run's seed and the evaluations done)."""
    host.num_evals += 1
    seed = settings.seed + 7919 * host.num_evals
    returns = evaluate(core.greedy_actions, state.agent.params, eval_envs, settings.eval_epsilon, seed)
    return [
        {"step": step, "seed": s, "eval_return": float(r.mean()), "eval_return_std": float(r.std())}
        for s, r in enumerate(returns)
    ]


def falls(before: int, step: int, period: int) -> bool:
    """Whether a multiple of ``period`` lies in ``(before, step]`` (a period of 0 never falls)."""
    return period > 0 and step // period != before // period


def training_loop(
    settings: LoopSettings,
    core: Core,
    state: TrainState,
    envs: HostEnvs,
    eval_envs: HostEnvs,
    start: LoopState | None = None,
    processors: Sequence = (),
) -> Iterator[Progress]:
    """Run env steps per seed up to ``settings.total_steps``, from ``start`` (a restored run;
    default: reset the envs and begin); yield ``Progress`` at each log, evaluation and checkpoint
    period, and once after the final evaluation, which always ends the run. ``processors``
    (``jaxdqn.host.processors``) make the rewards the replay stores from the env's; the logged
    returns stay the env's."""
    num_envs, last = settings.num_envs, settings.total_steps // settings.num_envs - 1
    host = start if start is not None else LoopState.begin(envs.reset())
    process = RewardProcessors(processors, host)
    reward_stats = RewardStats(envs.shape[0], host.reward_stats)
    float_obs = np.issubdtype(envs.obs_dtype, np.floating)
    stage, rows = run_stage(settings, envs), []

    def take_rows() -> tuple[Rows, int]:
        """The staged rows, their stored rewards added to the statistics first."""
        if stage.count:
            reward_stats.add(stage.reward[:, : stage.count], stage.reset[:, : stage.count])
        return stage.take()

    acting = Acting(core, state, np.zeros(envs.obs_shape, envs.obs_dtype), envs.num_actions)
    if host.noise is not None and host.scheduled is not None:  # a restored run, mid-block
        acting.new_block(host.noise, host.scheduled, host.network_noise)

    for it in range(host.iteration, last + 1):
        before, step = it * num_envs, (it + 1) * num_envs
        k = it % core.noise_block
        if k == 0 or host.noise is None or host.scheduled is None:
            state = next_block(core, state, host, acting, it - k)
        actions = acting.actions(state, host.obs, k)
        if step > settings.learning_starts:
            updates = crossings(max(before, settings.learning_starts), step, settings.train_freq)
            logged = metrics_logged(before, step, num_envs, settings.train_freq, settings.log_every)
            for u in range(updates):  # dispatched; the envs step meanwhile
                state, host.metrics = core.train_step(state, *take_rows(), it + 1, logged and u == updates - 1)
            if updates:
                acting.bind(state)  # ready: the previous update's result
        obs, reward, terminated, truncated = envs.step(actions)
        if float_obs:  # uint8 frames and bool grids are finite
            check_finite("observation", obs, step)
        check_finite("reward", reward, step)
        stored = process(reward, obs, terminated, host.resetting)
        stage.put(host.obs, actions, stored, terminated, truncated, host.resetting)
        if stage.full:
            state = core.add_rows(state, *take_rows())
        host.obs, host.iteration = obs, it + 1
        rows += finished_episodes(host, reward, terminated, truncated, step, process.report(stored))

        final = it == last
        log_now = falls(before, step, settings.log_every)
        eval_now = final or falls(before, step, settings.eval_every)
        checkpoint_now = final or falls(before, step, settings.checkpoint_every)
        if checkpoint_now:  # a checkpoint holds every row so far, and the processors' state
            state = core.add_rows(state, *take_rows()) if stage.count else state
            process.save(host)
            host.reward_stats = reward_stats.array()
        if log_now and host.metrics is not None:
            rows += metric_rows(host, core.actor.value_name, step, k)
        if eval_now:
            rows += evaluation_rows(settings, core, state, eval_envs, host, step)
        if log_now or eval_now or checkpoint_now:
            yield Progress(step, rows, state, host if checkpoint_now else None, reward_stats.array())
            rows = []
