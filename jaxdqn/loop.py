"""The host training loop as a generator over S seeds x E envs.

Per vector step: ``act_step`` (writes the previous row, returns actions: the only round trip),
then the update is dispatched asynchronously when due, then the envs step on the host while XLA
computes. Training metrics stay on device and are fetched every ``log_every`` steps; episode
statistics are kept in numpy. The generator yields a ``Progress`` at every log or evaluation,
so callers decide what to print or write; at a checkpoint period it also hands over the
``LoopState`` (iteration, pending outcome, running episodes, counters) to save.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import NamedTuple

import jax
import numpy as np

from jaxdqn.config import TrainConfig
from jaxdqn.core import Core
from jaxdqn.envs import HostEnvs
from jaxdqn.types import TrainState


class NonFiniteError(FloatingPointError):
    """NaN or Inf reached the run; the message names the env step and the seed."""


@dataclasses.dataclass
class LoopState:
    """The host side of a run between two vector steps: with the ``TrainState`` (and the envs'
    own state) it is everything a resumed run needs to continue exactly."""

    iteration: int  # vector steps done
    num_evals: int  # evaluations done (each one seeds its eval envs anew)
    obs: np.ndarray  # [S, E, ...] the observation to act on next
    reward: np.ndarray  # [S, E] float32 outcome of the previous step, whose row is still pending
    terminated: np.ndarray  # [S, E] bool
    truncated: np.ndarray  # [S, E] bool
    episode_return: np.ndarray  # [S, E] float64 return of the running episodes so far
    episode_length: np.ndarray  # [S, E] int64
    resetting: np.ndarray  # [S, E] bool: the next step is a NEXT_STEP reset step
    metrics: dict | None  # the latest update's metrics {name: [S]} (device arrays until fetched)

    @classmethod
    def begin(cls, obs: np.ndarray, iteration: int = 0, num_evals: int = 0) -> LoopState:
        """Fresh episodes from ``obs [S, E, ...]`` (a reset's observation)."""
        shape = obs.shape[:2]
        return cls(
            iteration=iteration,
            num_evals=num_evals,
            obs=obs,
            reward=np.zeros(shape, np.float32),
            terminated=np.zeros(shape, bool),
            truncated=np.zeros(shape, bool),
            episode_return=np.zeros(shape),
            episode_length=np.zeros(shape, np.int64),
            resetting=np.zeros(shape, bool),
            metrics=None,
        )

    def to_tree(self) -> dict:
        """A numpy copy for a checkpoint (counters as 0-d int64 arrays)."""
        tree = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return jax.tree.map(lambda x: np.array(jax.device_get(x)), tree)

    @classmethod
    def from_tree(cls, tree: dict) -> LoopState:
        return cls(**{**tree, "iteration": int(tree["iteration"]), "num_evals": int(tree["num_evals"])})


class Progress(NamedTuple):
    step: int  # env steps per seed done
    rows: list  # metric rows (dicts with "step" and "seed") since the last Progress
    state: TrainState
    checkpoint: LoopState | None  # the loop's state when a checkpoint is due here, else None


def crossings(before: int, after: int, period: int) -> int:
    """How many multiples of ``period`` lie in ``(before, after]``."""
    return after // period - before // period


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


def evaluate(greedy_actions: Callable, params, envs: HostEnvs, epsilon: float, seed: int) -> np.ndarray:
    """One episode in each of the E eval envs of every seed -> returns ``[S, E]``.

    Greedy actions come from ``greedy_actions(params [S, P], obs [S, E, ...]) -> [S, E]``; with
    ``epsilon > 0`` a numpy generator seeded by ``seed`` replaces each with a uniform action
    w.p. epsilon.
    """
    rng = np.random.default_rng(seed)
    obs = envs.reset(seed=seed)
    returns = np.zeros(envs.shape)
    finished = np.zeros(envs.shape, bool)
    while not finished.all():
        actions = np.asarray(greedy_actions(params, obs))
        if epsilon > 0:
            explore = rng.uniform(size=actions.shape) < epsilon
            actions = np.where(explore, rng.integers(0, envs.num_actions, actions.shape), actions)
        obs, reward, terminated, truncated = envs.step(actions)
        returns += np.where(finished, 0.0, reward)
        finished |= terminated | truncated
    return returns


def training_loop(
    cfg: TrainConfig, core: Core, state: TrainState, envs: HostEnvs, eval_envs: HostEnvs, start: LoopState | None = None
) -> Iterator[Progress]:
    """Run env steps per seed up to ``cfg.total_steps``, from ``start`` (a restored run; default:
    reset the envs and begin); yield ``Progress`` at each log, evaluation and checkpoint period,
    and once after the final evaluation, which always ends the run."""
    loop, num_envs = cfg.loop, cfg.num_envs
    num_members = envs.shape[0]  # cfg.num_seeds, times the settings of a sweep
    host = start if start is not None else LoopState.begin(envs.reset())
    rows: list[dict] = []
    last = cfg.total_steps // num_envs - 1

    def eval_rows(step):
        host.num_evals += 1
        seed = cfg.seed + 7919 * host.num_evals
        returns = evaluate(core.greedy_actions, state.agent.params, eval_envs, loop.eval_epsilon, seed)
        return [
            {"step": step, "seed": s, "eval_return": float(r.mean()), "eval_return_std": float(r.std())}
            for s, r in enumerate(returns)
        ]

    for it in range(host.iteration, last + 1):
        before, step = it * num_envs, (it + 1) * num_envs
        if it > 0 and it % core.noise_block == 0:
            state = core.refill_noise(state)
        state, actions = core.act_step(state, host.obs, host.reward, host.terminated, host.truncated)
        actions = np.asarray(actions)
        if step > loop.learning_starts:
            for _ in range(crossings(max(before, loop.learning_starts), step, loop.train_freq)):
                state, host.metrics = core.train_step(state)  # dispatched; the envs step meanwhile
        host.obs, host.reward, host.terminated, host.truncated = envs.step(actions)
        host.iteration = it + 1
        if np.issubdtype(host.obs.dtype, np.floating):  # uint8 frames and bool grids are finite
            check_finite("observation", host.obs, step)
        check_finite("reward", host.reward, step)

        live = ~host.resetting
        host.episode_return += np.where(live, host.reward, 0.0)
        host.episode_length += live
        host.resetting = host.terminated | host.truncated
        if host.resetting.any():
            for s, e in zip(*np.nonzero(host.resetting)):
                rows.append(
                    {
                        "step": step,
                        "seed": int(s),
                        "episodic_return": float(host.episode_return[s, e]),
                        "episodic_length": int(host.episode_length[s, e]),
                    }
                )
            host.episode_return[host.resetting], host.episode_length[host.resetting] = 0.0, 0

        final = it == last
        log_now = crossings(before, step, loop.log_every) > 0
        eval_now = final or (loop.eval_every > 0 and crossings(before, step, loop.eval_every) > 0)
        checkpoint_now = final or (cfg.checkpoint_every > 0 and crossings(before, step, cfg.checkpoint_every) > 0)
        if log_now and host.metrics is not None:
            fetched = jax.tree.map(np.asarray, host.metrics)
            for name in ("loss", "q_mean"):
                check_finite(f"training {name}", fetched[name], step)
            check_td_errors(fetched["td_nonfinite"], step)
            epsilon = np.asarray(core.epsilon(state))
            rows += [
                {"step": step, "seed": s, "epsilon": float(epsilon[s]), **{k: float(v[s]) for k, v in fetched.items()}}
                for s in range(num_members)
            ]
        if eval_now:
            rows += eval_rows(step)
        if log_now or eval_now or checkpoint_now:
            yield Progress(step, rows, state, host if checkpoint_now else None)
            rows = []
