"""C51 and Rainbow, 8 seeds each, beside the published or DQN figures they are meant to reach.

- ``c51``: the ``c51`` preset (CleanRL ``c51_jax.py``'s settings) on CartPole-v1, Acrobot-v1 and
  MountainCar-v0, 500k steps, against CleanRL's published ``c51_jax`` figures (3 seeds).
- ``lunarlander``: the ``rainbow`` preset on LunarLander-v3, 500k steps (goal: mean >= 250, every
  seed >= 200; the ``lunarlander`` DQN preset's figure is in RESULTS.md).
- ``cartpole``: ``rainbow`` against ``cartpole-fast`` on CartPole-v1, 100k steps evaluated every
  5k: the area under the eval curve (``jaxdqn.host.metrics.area_under_curve``).

Each run is ``jaxdqn train`` in its own process into ``runs/rainbow/NAME``; then a table and one
learning-curve PNG per part. MinAtar: ``python benchmarks/minatar.py --presets minatar
rainbow-minatar``.

    pip install -e ".[bench]"
    python benchmarks/rainbow.py [--parts c51 lunarlander cartpole] [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from returns import curves_png, train_preset

from jaxdqn.host.metrics import area_under_curve
from jaxdqn.host.runs import load_curves

# CleanRL's published c51_jax.py returns (3 seeds, 500k steps)
CLEANRL_C51 = {"CartPole-v1": (491.07, 9.70), "Acrobot-v1": (-86.74, 2.19), "MountainCar-v0": (-174.30, 36.35)}
CARTPOLE_FLAGS = ["--env-id", "CartPole-v1", "--total-steps", "100000", "--loop.eval-every", "5000"]
# part -> [(run name, preset, flags)]
PARTS = {
    "c51": [(f"c51-{env.split('-')[0].lower()}", "c51", ["--env-id", env]) for env in CLEANRL_C51],
    "lunarlander": [("rainbow-lunarlander", "rainbow", [])],
    "cartpole": [("cartpole-fast", "cartpole-fast", CARTPOLE_FLAGS), ("rainbow-cartpole", "rainbow", CARTPOLE_FLAGS)],
}
ROOT = Path("runs/rainbow")


def row(name: str) -> str:
    s = json.loads((ROOT / name / "summary.json").read_text())
    stats = s["final_eval_return_stats"]
    published = CLEANRL_C51.get(s["env_id"]) if name.startswith("c51") else None
    auc = area_under_curve(*load_curves(ROOT / name, "eval_return"))
    seeds = ", ".join(f"{r:.0f}" for r in s["final_eval_return"])
    return (
        f"| {name} | {s['env_id']} | {s['num_seeds']} x {s['total_steps']:,} | {stats['mean']:.2f} +- "
        f"{stats['std']:.2f} | {stats['iqm']:.2f} | {seeds} | {auc.mean():.2f} +- {auc.std():.2f} | "
        f"{f'{published[0]:.2f} +- {published[1]:.2f}' if published else '-'} | {s['wall_s']:.0f} |"
    )


def plot(part: str) -> Path:
    runs = PARTS[part]
    summary = json.loads((ROOT / runs[0][0] / "summary.json").read_text())
    lines = [(name, ROOT / name, "eval_return", None) for name, _, _ in runs]
    title = f"{part}: {summary['num_seeds']} seeds, greedy evaluation (mean, 95% CI)"
    return curves_png(lines, "greedy eval return", title, f"rainbow_{part}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    parser.add_argument("--num-seeds", type=int, default=8)
    parser.add_argument("--plot-only", action="store_true", help="re-plot existing runs")
    args = parser.parse_args()
    start = time.perf_counter()
    if not args.plot_only:
        for part in args.parts:
            for name, preset, flags in PARTS[part]:
                train_preset(preset, args.num_seeds, ROOT / name, *flags)
        print(f"\nruntime of this script: {time.perf_counter() - start:.0f} s\n")
    print(
        "| run | env | seeds x steps | final eval (mean +- std) | IQM | per seed | eval AUC / step | "
        "CleanRL c51_jax published | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for part in args.parts:
        for name, _, _ in PARTS[part]:
            print(row(name))
        print(f"  plot: {plot(part)}")


if __name__ == "__main__":
    main()
