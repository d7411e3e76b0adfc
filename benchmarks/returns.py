"""Final returns of the classic presets over 8 seeds, beside CleanRL's published figures.

Runs ``jaxdqn train --preset NAME --num-seeds 8`` for cartpole, acrobot, mountaincar (CleanRL's
``dqn_jax.py`` settings, 500k steps) and lunarlander-per (jaxdqn's LunarLander settings: Double +
Dueling + 3-step with prioritized replay; ``lunarlander`` is its uniform twin), each in its own process,
into ``runs/returns/NAME``; then prints a table (final eval return mean +- std and IQM over seeds,
wall time) and saves one learning-curve PNG per env (mean over seeds, 95% bootstrap band).

    pip install -e ".[bench]"
    python benchmarks/returns.py [--presets cartpole acrobot mountaincar lunarlander-per] [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from jaxdqn.host.plots import new_figure, plot_curve, save_figure
from jaxdqn.host.runs import load_curves

CLEANRL = {"CartPole-v1": (498.38, 2.29), "Acrobot-v1": (-88.89, 1.56), "MountainCar-v0": (-188.90, 11.78)}
ROOT = Path("runs/returns")
PLOTS = Path(__file__).parent / "plots"


def train_preset(name: str, num_seeds: int, out: Path, *flags: str) -> None:
    """``jaxdqn train --preset NAME`` in its own process."""
    cmd = ["jaxdqn", "train", "--preset", name, "--num-seeds", str(num_seeds), "--out", str(out), *flags]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)


def curves_png(lines, ylabel: str, title: str, name: str, reference: tuple[float, str] | None = None) -> Path:
    """``PLOTS/NAME.png``: one mean-and-95%-band curve per ``(label, run, key, bin_steps)`` of
    ``lines`` against env steps, and an optional dashed ``(value, label)`` reference line."""
    fig = new_figure((6, 4))
    ax = fig.subplots()
    for label, run, key, bin_steps in lines:
        plot_curve(ax, *load_curves(run, key, bin_steps), label)
    if reference:
        ax.axhline(reference[0], color="gray", ls="--", lw=1, label=reference[1])
    ax.set(xlabel="env steps per seed", ylabel=ylabel, title=title)
    ax.legend(loc="lower right")
    return save_figure(fig, PLOTS / f"{name}.png", dpi=110)


def plot(name: str, run: Path) -> Path:
    summary = json.loads((run / "summary.json").read_text())
    lines = [
        ("training episodes", run, "episodic_return", 10_000),
        ("greedy evaluation", run, "eval_return", None),
    ]
    published = CLEANRL.get(summary["env_id"])
    reference = (published[0], "CleanRL dqn_jax (published)") if published else None
    title = f"{summary['env_id']}: {summary['num_seeds']} seeds, mean and 95% bootstrap CI"
    return curves_png(lines, "episodic return", title, name, reference)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--presets", nargs="+", default=["cartpole", "acrobot", "mountaincar", "lunarlander-per"])
    parser.add_argument("--num-seeds", type=int, default=8)
    parser.add_argument("--plot-only", action="store_true", help="re-plot existing runs")
    args = parser.parse_args()
    start = time.perf_counter()
    for name in args.presets:
        if not args.plot_only:
            train_preset(name, args.num_seeds, ROOT / name)
    print(f"\nruntime of this script: {time.perf_counter() - start:.0f} s\n")
    print(
        "| preset | env | seeds x steps | final eval return (mean +- std) | IQM | CleanRL published | wall (s) | SPS |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.presets:
        run = ROOT / name
        s = json.loads((run / "summary.json").read_text())
        stats = s["final_eval_return_stats"]
        ref = CLEANRL.get(s["env_id"])
        ref_text = f"{ref[0]:.2f} +- {ref[1]:.2f}" if ref else "-"
        print(
            f"| {name} | {s['env_id']} | {s['num_seeds']} x {s['total_steps']:,} | {stats['mean']:.2f} +- "
            f"{stats['std']:.2f} | {stats['iqm']:.2f} | {ref_text} | {s['wall_s']:.0f} | {s['sps']:,.0f} |"
        )
        print(f"  plot: {plot(name, run)}", file=sys.stderr)


if __name__ == "__main__":
    main()
