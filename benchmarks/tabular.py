"""Tabular Q-learning and its family (``jaxdqn tabular``): speed against a plain numpy loop, and
two figures of Sutton and Barto (2018) reproduced.

- ``speed``: Q-learning on FrozenLake8x8-v1 (slippery), 8 seeds x ``--steps`` env steps: one
  ``jaxdqn tabular`` process (the seeds vmapped, the envs stepped on the host) against a plain
  loop in this process over the same 8 seeds one after the other (a gymnasium env, a numpy
  table, the same epsilon schedule and update). Both timed over their training loop, evaluation
  left out; the ratio is the loop's time over jaxdqn's.
- ``cliff``: Example 6.6, CliffWalking-v1 with epsilon 0.1, alpha 0.5, undiscounted, 8 seeds x
  20k steps: the greedy path each seed learned (its return: -13 along the cliff, -15 or -17
  further up) and the online return of the episodes (``plots/tabular_cliffwalking.png``).
- ``bias``: Figure 6.5, the maximization-bias MDP (``jaxdqn/MaximizationBias-v0``: 10 actions
  at B), epsilon 0.1, alpha 0.1, gamma 1: the share of seeds going left from A per episode, for
  Q-learning and Double Q-learning over 1,000 seeds (``plots/tabular_maximization_bias.png``).

    pip install -e ".[bench]"
    python benchmarks/tabular.py [--parts speed cliff bias] [--steps 100000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from jaxdqn.config import TabularConfig
from jaxdqn.host.plots import new_figure, plot_curve, save_figure
from jaxdqn.host.tabular import train_tabular
from jaxdqn.presets import get_tabular_preset

ROOT = Path("runs/tabular")
PLOTS = Path(__file__).parent / "plots"
SEEDS = 8


def numpy_q_learning(cfg: TabularConfig, seed_index: int) -> np.ndarray:
    """One seed of ``cfg``'s Q-learning as a plain loop: a gymnasium env, a numpy table, epsilon
    linear from ``start_e`` to ``end_e`` over ``exploration_fraction``, random tie-breaking."""
    env = gym.make(cfg.env_id)
    rng = np.random.default_rng([cfg.seed, seed_index])
    q = np.zeros((env.observation_space.n, env.action_space.n))
    decay = max(1, int(cfg.exploration_fraction * cfg.total_steps))
    s, _ = env.reset(seed=cfg.seed + seed_index)
    for t in range(cfg.total_steps):
        epsilon = cfg.start_e + (cfg.end_e - cfg.start_e) * min(t / decay, 1.0)
        if rng.random() < epsilon:
            a = int(rng.integers(env.action_space.n))
        else:
            row = q[s]
            a = int(rng.choice(np.flatnonzero(row == row.max())))
        s2, r, terminated, truncated, _ = env.step(a)
        q[s, a] += cfg.alpha * (r + cfg.gamma * (not terminated) * q[s2].max() - q[s, a])
        s = s2
        if terminated or truncated:
            s, _ = env.reset()
    env.close()
    return q


def speed(steps: int) -> None:
    cfg = dataclasses.replace(
        get_tabular_preset("frozenlake8x8"), num_seeds=SEEDS, total_steps=steps, eval_every=0, eval_episodes=1
    )
    result = train_tabular(cfg, progress=False)
    start = time.perf_counter()
    for i in range(SEEDS):
        numpy_q_learning(cfg, i)
    loop = time.perf_counter() - start
    ours = result.summary["wall_s"]
    print(f"# speed: Q-learning on {cfg.env_id}, {SEEDS} seeds x {steps:,} steps; {platform.machine()}, "
          f"Python {platform.python_version()}")  # fmt: skip
    print("| run | wall (s) | env steps/s (all seeds) |\n|---|---|---|")
    for name, wall in (
        (f"jaxdqn tabular, {SEEDS} seeds in one process (compilation included)", ours),
        (f"plain numpy loop, the {SEEDS} seeds one after another", loop),
    ):
        print(f"| {name} | {wall:.1f} | {SEEDS * steps / wall:,.0f} |")  # fmt: skip
    print(f"\nratio (loop / jaxdqn): {loop / ours:.2f}x\n")


def episodes(run: Path) -> dict[int, list[dict]]:
    by_seed: dict[int, list[dict]] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "episodic_return" in row:
            by_seed.setdefault(row["seed"], []).append(row)
    return by_seed


def per_episode(run: Path, key, count: int) -> np.ndarray:
    """``[S, count]``: ``key(row)`` of each seed's first ``count`` episodes."""
    return np.array([[key(row) for row in rows[:count]] for rows in episodes(run).values()], np.float64)


def cliff() -> None:
    runs = {}
    for algo in ("q-learning", "sarsa"):
        out = ROOT / f"cliff-{algo}"
        cfg = dataclasses.replace(get_tabular_preset("cliffwalking"), algo=algo, num_seeds=SEEDS, out=str(out))
        runs[algo] = (train_tabular(cfg, progress=False), out)
    count = min(len(rows) for _, out in runs.values() for rows in episodes(out).values())
    fig = new_figure((6, 4))
    ax = fig.subplots()
    print("# cliff: CliffWalking-v1, epsilon 0.1, alpha 0.5, gamma 1, 8 seeds x 20,000 steps\n")
    print("| algo | greedy return per seed | online return, episodes 100+ (mean over seeds) |\n|---|---|---|")
    for algo, (result, out) in runs.items():
        returns = per_episode(out, lambda row: row["episodic_return"], count)
        # mean over windows of 10 episodes, as Sutton and Barto smooth their Figure 6.4
        smooth = returns[:, : count // 10 * 10].reshape(len(returns), -1, 10).mean(axis=2)
        plot_curve(ax, np.arange(1, smooth.shape[1] + 1) * 10, np.maximum(smooth, -100), algo)
        greedy = ", ".join(f"{r:g}" for r in result.summary["final_eval_return"])
        print(f"| {algo} | {greedy} | {returns[:, 100:].mean():.1f} |")
    ax.set(xlabel="episodes", ylabel="online return per episode (clipped at -100)", ylim=(-100, 0))
    ax.set_title("CliffWalking-v1 (S&B Ex. 6.6): 8 seeds, 95% CI")
    ax.legend(loc="lower right")
    print(f"\n{save_figure(fig, PLOTS / 'tabular_cliffwalking.png', dpi=110)}\n")


def bias(num_seeds: int = 1000, total_steps: int = 500) -> None:
    fig = new_figure((6, 4))
    ax = fig.subplots()
    print(f"# bias: jaxdqn/MaximizationBias-v0, {num_seeds} seeds, epsilon 0.1, alpha 0.1, gamma 1\n")
    print("| algo | % left, episodes 1-10 | 11-50 | 51-150 | wall (s) |\n|---|---|---|---|---|")
    for algo in ("q-learning", "double-q"):
        out = ROOT / f"bias-{algo}"
        cfg = TabularConfig(
            env_id="jaxdqn/MaximizationBias-v0", algo=algo, num_seeds=num_seeds, total_steps=total_steps,
            gamma=1.0, alpha=0.1, start_e=0.1, end_e=0.1, eval_every=0, eval_episodes=1, out=str(out),
        )  # fmt: skip
        start = time.perf_counter()
        train_tabular(cfg, progress=False)
        wall = time.perf_counter() - start
        left = 100 * per_episode(out, lambda row: row["episodic_length"] == 2, 150)
        plot_curve(ax, np.arange(1, left.shape[1] + 1), left, algo)
        share = left.mean(axis=0)
        windows = " | ".join(f"{share[lo:hi].mean():.1f}" for lo, hi in ((0, 10), (10, 50), (50, 150)))
        print(f"| {algo} | {windows} | {wall:.0f} |")
    ax.axhline(5, color="gray", ls="--", lw=1, label="optimal (epsilon-greedy): 5%")
    ax.set(xlabel="episodes", ylabel="% left actions from A", ylim=(0, 100))
    ax.set_title(f"Maximization bias (S&B Fig. 6.5): {num_seeds} seeds, 95% CI")
    ax.legend(loc="upper right")
    print(f"\n{save_figure(fig, PLOTS / 'tabular_maximization_bias.png', dpi=110)}\n")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--parts", nargs="+", default=["speed", "cliff", "bias"], choices=["speed", "cliff", "bias"])
    parser.add_argument("--steps", type=int, default=100_000, help="env steps per seed of the speed part")
    args = parser.parse_args()
    for part in args.parts:
        if part == "speed":
            speed(args.steps)
        elif part == "cliff":
            cliff()
        else:
            bias()


if __name__ == "__main__":
    main()
