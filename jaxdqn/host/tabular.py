"""``jaxdqn tabular``: a multi-seed tabular run (``jaxdqn.tabular``) on envs with Discrete
observations, stepped on the host, with the output folder of ``jaxdqn train``.

Per env step the host passes the transition the envs just answered and one row of uniforms to
the jitted, seed-vmapped ``step`` (one call, whose actions are the only round trip), then steps
the envs. The uniforms come from one numpy generator per seed (``[seed, i, UNIFORM_STREAM]``), in
blocks, so seed ``i``'s run is the same alone or beside others, and the per-step program draws
nothing; the schedule's values are computed once for the whole run.

Output folder (``cfg.out``): ``config.json``, ``metrics.jsonl`` (episode rows, ``eval_return``
rows), ``summary.json`` (``final_eval_return`` per seed and its statistics, ``q_error`` with
``report``) and ``tables.npy``, the ``[S, N, A]`` tables the policy acts on, which ``jaxdqn
eval`` reads; ``jaxdqn plot`` reads the run like any other.
"""

from __future__ import annotations

import dataclasses
import json
import time
import typing
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn.config import TabularConfig
from jaxdqn.host.envs import HostEnvs, make_env
from jaxdqn.host.loop import LoopState, check_finite, crossings, evaluate, finished_episodes
from jaxdqn.host.metrics import JsonlWriter, ProgressBar, evaluation_result, summarize
from jaxdqn.policy import anneal_schedule
from jaxdqn.tabular import methods as tabular
from jaxdqn.tabular.programs import TabularCore, make_tabular_core, pack_tabular_inputs

UNIFORM_STREAM = 0x7AB1  # mixed into each seed's generator, apart from the envs' seeds
BLOCK = 4096  # env steps of uniforms drawn at once
EVAL_STEP_LIMIT = 10_000  # a greedy policy may never reach an end (CliffWalking has no time limit)
TABLES = "tables.npy"


class TabularResult(NamedTuple):
    summary: dict
    tables: np.ndarray  # [S, N, A] float32 the values each seed acts on
    config: TabularConfig


def discrete_size(env_id: str, envs: HostEnvs) -> int:
    """The number of states, or a ``ValueError`` for observations that are not ``Discrete``."""
    space = envs.observation_space
    if not isinstance(space, gym.spaces.Discrete):
        raise ValueError(
            f"env_id={env_id!r} observes {space}; jaxdqn tabular needs Discrete observations (toy-text envs such "
            "as FrozenLake-v1, CliffWalking-v1, Taxi-v4). Use jaxdqn train for this env."
        )
    return int(space.n)


def valid_actions(env_id: str, num_states: int, num_actions: int) -> np.ndarray:
    """``[N, A]`` bool: the env's ``unwrapped.valid_actions`` where it declares which actions
    each state allows (e.g. ``jaxdqn/MaximizationBias-v0``), else all True."""
    with make_env(env_id) as env:
        declared = getattr(env.unwrapped, "valid_actions", None)
    return np.ones((num_states, num_actions), bool) if declared is None else np.asarray(declared, bool)


def schedule_values(cfg: TabularConfig) -> np.ndarray:
    """``[total_steps]`` float32 epsilon (or temperature) at each env step."""
    start, end = (cfg.start_temperature, cfg.end_temperature) if cfg.policy == "boltzmann" else (cfg.start_e, cfg.end_e)
    schedule = anneal_schedule(cfg.schedule, cfg.total_steps)
    return np.asarray(schedule(jnp.arange(cfg.total_steps), start, end, cfg.exploration_fraction), np.float32)


class Uniforms:
    """``[S, 4]`` uniforms per env step from one generator per seed, drawn ``BLOCK`` steps at a time."""

    def __init__(self, seed: int, num_seeds: int):
        self.generators = [np.random.default_rng([seed, i, UNIFORM_STREAM]) for i in range(num_seeds)]
        self.block = np.empty((0,))

    def at(self, step: int) -> np.ndarray:
        k = step % BLOCK
        if k == 0 or not len(self.block):
            self.block = np.stack([g.random((BLOCK, 4), np.float32) for g in self.generators], axis=1)
        return self.block[k]


def greedy_actions(tables: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """``argmax_a tables[s, obs[s, e], a]`` ``[S, E]`` for observations ``obs [S, E]``."""
    return tables[np.arange(len(tables))[:, None], obs].argmax(axis=-1)


def reachable(P: dict, start: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``[N]`` bool: the states a policy (``actions [N]``) can visit from the states with positive
    ``start`` probability under the model ``P`` (episodes end at terminal transitions)."""
    seen = np.zeros(len(P), bool)
    frontier = [int(s) for s in np.flatnonzero(start > 0)]
    while frontier:
        s = frontier.pop()
        if seen[s]:
            continue
        seen[s] = True
        frontier += [int(s2) for p, s2, _, done in P[s][int(actions[s])] if p > 0 and not done and not seen[s2]]
    return seen


def q_error(env_id: str, tables: np.ndarray, gamma: float) -> dict:
    """How far each seed's table is from ``Q*`` (``tabular.value_iteration`` of the env's model):
    ``max |Q - Q*|`` over every entry (``all_states``), over every action of the states its
    greedy policy visits (``visited_states``, ``reachable``) and over the greedy actions there
    (``visited_greedy``); ``optimal_share``: the share of those states where the greedy action
    is optimal (within 1e-6 of ``max_a Q*``)."""
    with make_env(env_id) as env:
        model = typing.cast(typing.Any, env.unwrapped)
        if not hasattr(model, "P"):
            raise ValueError(f"env_id={env_id!r} has no model (env.unwrapped.P) to compute Q* from; drop --report.")
        P, start = model.P, np.asarray(model.initial_state_distrib)
    q_star = tabular.value_iteration(P, gamma)
    errors = np.abs(tables - q_star)
    greedy = tables.argmax(axis=2)  # [S, N]
    visited = [reachable(P, start, actions) for actions in greedy]
    greedy_error = np.take_along_axis(errors, greedy[..., None], axis=2)[..., 0]  # [S, N]
    optimal = np.take_along_axis(q_star[None], greedy[..., None], axis=2)[..., 0] >= q_star.max(axis=1) - 1e-6
    return {
        "all_states": errors.max(axis=(1, 2)).tolist(),
        "visited_states": [float(error[mask].max()) for error, mask in zip(errors, visited, strict=True)],
        "visited_greedy": [float(error[mask].max()) for error, mask in zip(greedy_error, visited, strict=True)],
        "optimal_share": [float(ok[mask].mean()) for ok, mask in zip(optimal, visited, strict=True)],
        "visited_count": [int(mask.sum()) for mask in visited],
    }


def train_tabular(cfg: TabularConfig, *, progress: bool = True, report: bool = False) -> TabularResult:
    """Run ``cfg`` and write its output folder; ``report`` adds ``q_error`` (needs the env's model).
    A non-Discrete observation space is refused before any compute, and a NaN/Inf reward stops
    the run (``NonFiniteError`` naming the step and seed)."""
    num_seeds = cfg.num_seeds
    envs = HostEnvs(cfg.env_id, num_seeds, 1, seed=cfg.seed)
    eval_envs = HostEnvs(cfg.env_id, num_seeds, cfg.eval_episodes, seed=cfg.seed + 1, training=False)
    out = Path(cfg.out) if cfg.out else None
    writer = bar = None
    try:
        num_states = discrete_size(cfg.env_id, envs)
        one = tabular.init(num_states, envs.num_actions, cfg.algo, cfg.q_init)
        state = jax.tree.map(lambda leaf: jnp.stack([leaf] * num_seeds), one)
        valid = valid_actions(cfg.env_id, num_states, envs.num_actions)
        one_seed = tabular.make_step(
            cfg.algo, cfg.policy, valid, gamma=cfg.gamma, alpha=cfg.alpha, omega=cfg.alpha_exponent
        )
        programs = make_tabular_core(one_seed)
        values, uniforms = schedule_values(cfg), Uniforms(cfg.seed, num_seeds)
        if out:
            out.mkdir(parents=True, exist_ok=True)
            (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
            writer = JsonlWriter(out / "metrics.jsonl", truncate_to=0)
        bar = ProgressBar(cfg.total_steps, num_seeds) if progress else None
        host = LoopState.begin(envs.reset())  # [S, 1]: one env per seed
        obs = host.obs[:, 0]
        last = (obs, np.zeros(num_seeds, np.int32), np.zeros(num_seeds, np.float32), np.zeros(num_seeds, bool))
        learns, num_evals = np.zeros(num_seeds, bool), 0
        final: dict[int, float] = {}
        clock = time.perf_counter()
        for it in range(cfg.total_steps + 1):  # the extra call learns the last step's transition
            s, a, r, terminated = last
            transition = tabular.Transition(s, a, r, terminated, obs, learns)
            value = np.full(num_seeds, values[min(it, cfg.total_steps - 1)])
            state, actions = programs.step(state, pack_tabular_inputs(transition, uniforms.at(it), value))
            if it == cfg.total_steps:
                break
            actions = np.asarray(actions)
            learns = ~host.resetting[:, 0]  # a reset step's action was ignored: no transition
            next_obs, reward, terminated, truncated = envs.step(actions[:, None])
            check_finite("reward", reward, it + 1)  # a NaN reward would poison the table for good
            rows = finished_episodes(host, reward, terminated, truncated, it + 1)
            last, obs = (obs, actions, reward[:, 0], terminated[:, 0]), next_obs[:, 0]
            if cfg.eval_every and crossings(it, it + 1, cfg.eval_every) and it + 1 < cfg.total_steps:
                num_evals += 1
                rows += eval_rows(programs, state, eval_envs, cfg.seed + 7919 * num_evals, it + 1, final)
            if rows and writer:
                writer.write(rows)
            if rows and bar:
                bar.update(it + 1, rows)
        elapsed = time.perf_counter() - clock
        rows = eval_rows(programs, state, eval_envs, cfg.seed + 7919 * (num_evals + 1), cfg.total_steps, final)
        if writer:
            writer.write(rows)
        if bar:
            bar.update(cfg.total_steps, rows)
    finally:
        for closable in (bar, writer, envs, eval_envs):
            if closable:
                closable.close()
    tables = np.asarray(programs.acting_values(state))
    returns = [final[m] for m in range(num_seeds)]
    summary = {
        "env_id": cfg.env_id,
        "algo": cfg.algo,
        "num_seeds": num_seeds,
        "total_steps": cfg.total_steps,
        "wall_s": elapsed,
        "sps": cfg.total_steps * num_seeds / elapsed,
        "final_eval_return": returns,
        "final_eval_return_stats": summarize(returns),
        "eval_episodes": cfg.eval_episodes,
    }
    if report:
        summary["q_error"] = q_error(cfg.env_id, tables, cfg.gamma)
    if out:
        np.save(out / TABLES, tables)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return TabularResult(summary, tables, cfg)


def eval_rows(programs: TabularCore, state, eval_envs: HostEnvs, seed: int, step: int, final: dict) -> list[dict]:
    """Greedy evaluation of every seed's table (``eval_episodes`` episodes each, in parallel
    envs, cut at ``EVAL_STEP_LIMIT`` steps); records each seed's mean in ``final``."""
    tables = np.asarray(programs.acting_values(state))
    returns = evaluate(greedy_actions, tables, eval_envs, 0.0, seed, max_steps=EVAL_STEP_LIMIT)
    final.update({s: float(r.mean()) for s, r in enumerate(returns)})
    return [
        {"step": step, "seed": s, "eval_return": float(r.mean()), "eval_return_std": float(r.std())}
        for s, r in enumerate(returns)
    ]


def evaluate_tables(run_dir, episodes: int, epsilon: float, seed: int) -> dict:
    """``jaxdqn eval`` of a tabular run: ``episodes`` episodes per seed of its saved tables (each
    action uniform w.p. ``epsilon``), with ``jaxdqn.host.evaluation.evaluate_run``'s result."""
    run_dir = Path(run_dir)
    cfg = TabularConfig(**json.loads((run_dir / "config.json").read_text()))
    tables = np.load(run_dir / TABLES)
    envs = HostEnvs(cfg.env_id, len(tables), episodes, seed=seed, training=False)
    try:
        returns = evaluate(greedy_actions, tables, envs, epsilon, seed, max_steps=EVAL_STEP_LIMIT)
    finally:
        envs.close()
    return evaluation_result(run_dir, cfg.env_id, cfg.total_steps, episodes, epsilon, seed, returns)
