"""Uniform against prioritised replay, 8 seeds, on CartPole-v1 and LunarLander-v3.

Each pair differs only in ``--replay.prioritized``: ``cartpole-fast`` / ``cartpole-per`` (100k
steps, evaluated every 5k) and ``lunarlander`` / ``lunarlander-per`` (500k steps, every 50k), each
run in its own process into ``runs/per/NAME``. Prints final eval return (mean +- std, IQM) and
the area under the eval curve (trapezoid over env steps, divided by the steps: a mean return over
the run, so higher means learning sooner), and saves one PNG per env with both curves.

    pip install -e ".[bench]"
    python benchmarks/per.py [--envs cartpole lunarlander] [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from returns import curves_png, train_preset

from jaxdqn.host.metrics import area_under_curve
from jaxdqn.host.runs import load_curves

PAIRS = {
    "cartpole": (("cartpole-fast", "cartpole-per"), ["--total-steps", "100000", "--loop.eval-every", "5000"]),
    "lunarlander": (("lunarlander", "lunarlander-per"), []),
}
ROOT = Path("runs/per")


def plot(env: str, names: tuple[str, ...]) -> Path:
    summary = json.loads((ROOT / names[0] / "summary.json").read_text())
    title = f"{summary['env_id']}: uniform vs prioritised, {summary['num_seeds']} seeds (95% CI)"
    lines = [(name, ROOT / name, "eval_return", None) for name in names]
    return curves_png(lines, "greedy eval return", title, f"per_{env}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", nargs="+", default=list(PAIRS), choices=list(PAIRS))
    parser.add_argument("--num-seeds", type=int, default=8)
    parser.add_argument("--plot-only", action="store_true", help="re-plot existing runs")
    args = parser.parse_args()
    start = time.perf_counter()
    if not args.plot_only:
        for env in args.envs:
            names, flags = PAIRS[env]
            for name in names:
                train_preset(name, args.num_seeds, ROOT / name, *flags)
        print(f"\nruntime of this script: {time.perf_counter() - start:.0f} s\n")
    columns = [
        "preset",
        "env",
        "seeds x steps",
        "final eval (mean +- std)",
        "IQM",
        "eval AUC / step (mean +- std)",
        "wall (s)",
        "SPS",
    ]
    print("| " + " | ".join(columns) + " |")
    print("|---|---|---|---|---|---|---|---|")
    for env in args.envs:
        names, _ = PAIRS[env]
        for name in names:
            s = json.loads((ROOT / name / "summary.json").read_text())
            stats = s["final_eval_return_stats"]
            auc = area_under_curve(*load_curves(ROOT / name, "eval_return"))
            print(
                f"| {name} | {s['env_id']} | {s['num_seeds']} x {s['total_steps']:,} | {stats['mean']:.2f} +- "
                f"{stats['std']:.2f} | {stats['iqm']:.2f} | {auc.mean():.2f} +- {auc.std():.2f} | "
                f"{s['wall_s']:.0f} | {s['sps']:,.0f} |"
            )
        print(f"  plot: {plot(env, names)}")


if __name__ == "__main__":
    main()
