"""The runs of the "Debugging DQN" page (``docs/debugging.md``): one healthy run and one built
to show each red flag, each followed by ``jaxdqn doctor``, and one figure of the evidence.

Every run is the ``cartpole`` preset, short (learning from 1,000 steps, a log every 500, an
evaluation every 5,000), with one thing broken; the healthy run is ``cartpole-fast`` as it is.
Runs go to ``runs/red_flags/NAME`` (a finished run is kept, so the script can be stopped and
started again); the doctor reports go to ``runs/red_flags/NAME/doctor.txt`` and are printed;
the figure is ``plots/red_flags.png``: max Q and the discounted return-to-go of the diverging,
overestimating and healthy runs, and the evaluations of the collapsing run's flagged seeds.

    python benchmarks/red_flags.py [--runs healthy divergence ...] [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

from jaxdqn.host.plots import new_figure, plot_curve, save_figure, seed_statistic
from jaxdqn.host.red_flags import mean_return_to_go
from jaxdqn.host.runs import load_curves, read_rows

ROOT = Path("runs/red_flags")
PLOTS = Path(__file__).parent / "plots"
SHORT = [
    "--preset", "cartpole", "--total-steps", "10000", "--num-seeds", "4", "--loop.learning-starts", "1000",
    "--loop.log-every", "500", "--loop.eval-every", "5000", "--loop.eval-episodes", "5",
]  # fmt: skip
NO_TARGET = ["--agent.no-target-network"]
BROKEN_SETTINGS = [
    "--replay.capacity", "2000", "--optim.learning-rate", "0.005", "--agent.target-update-period", "1",
    "--explore.exploration-fraction", "0.02", "--replay.batch-size", "8",
]  # fmt: skip
LR_005 = ["--optim.learning-rate", "0.05"]
OVERESTIMATING = ["--replay.gamma", "0.999", "--optim.learning-rate", "3e-3", "--loop.learning-starts", "2000"]
RUNS = {
    "healthy": ["--preset", "cartpole-fast"],
    "settings": [*SHORT, *BROKEN_SETTINGS],
    "large-rewards": [*SHORT, "--total-steps", "3000", "--env.reward-scale", "1000"],
    "narrow-support": [*SHORT, "--network.distributional"],  # C51's default [-10, 10]
    "wide-support": [*SHORT, "--network.distributional", "--network.v-min", "-5000", "--network.v-max", "5000"],
    "divergence": [*SHORT, "--total-steps", "15000", "--optim.learning-rate", "0.5", *NO_TARGET],
    # lr 0.05 makes a chaotic run in which some seeds learn and lose it: 16 seeds, so that some do
    "collapse": [*SHORT, "--total-steps", "40000", "--num-seeds", "16", "--loop.log-every", "1000", *LR_005],
    "overestimation": [*SHORT, *OVERESTIMATING, *NO_TARGET],
    "q-collapsed": [*SHORT, "--total-steps", "20000", "--optim.learning-rate", "1e-7"],
}


def train(name: str, flags: list[str]) -> None:
    out = ROOT / name
    if (out / "summary.json").exists():
        print(f"{out}: finished, kept", flush=True)
        return
    subprocess.run(["jaxdqn", "train", *flags, "--out", str(out)], check=True, stderr=subprocess.DEVNULL)


def doctor(name: str) -> str:
    """``jaxdqn doctor``'s report of the run, also kept in its folder."""
    result = subprocess.run(["jaxdqn", "doctor", str(ROOT / name)], capture_output=True, text=True)
    (ROOT / name / "doctor.txt").write_text(result.stdout)
    return f"$ jaxdqn doctor {ROOT / name}   # exit status {result.returncode}\n{result.stdout}"


def returns_to_go(run: Path, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed mean discounted return-to-go of the episodes, binned as ``load_curves`` bins."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    episodes = [row for row in rows if "episodic_return" in row]
    seeds = sorted({row["seed"] for row in episodes})
    steps = np.unique([row["step"] // 500 * 500 + 500 for row in episodes])
    values = np.full((len(seeds), len(steps)), np.nan)
    for i, seed in enumerate(seeds):
        for j, step in enumerate(steps):
            mine = [r for r in episodes if r["seed"] == seed and step - 500 < r["step"] <= step]
            if mine:
                values[i, j] = np.mean(
                    [mean_return_to_go(r["episodic_return"], r["episodic_length"], gamma) for r in mine]
                )
    return steps, values


def figure() -> Path:
    fig = new_figure((11, 3.6))
    axes = fig.subplots(1, 3)
    panels = [("divergence", 0.99, True), ("overestimation", 0.999, False)]
    for ax, (name, gamma, log) in zip(axes, panels):
        run = ROOT / name
        plot_curve(ax, *load_curves(run, "q_max", 500), "max Q of the sampled batch")
        plot_curve(ax, *load_curves(run, "q_mean", 500), "mean Q")
        plot_curve(ax, *returns_to_go(run, gamma), "discounted return-to-go of the episodes")
        ax.axhline(1 / (1 - gamma), color="gray", ls="--", lw=1, label="r_max / (1 - gamma)")
        ax.set(xlabel="env steps per seed", title=f"{name} (4 seeds)")
        if log:  # Q spans orders of magnitude; the log axis drops what is not positive
            ax.set_yscale("log")
            ax.set_ylim(bottom=1.0)
        ax.legend(fontsize=7)
    ax = axes[2]
    steps, values = load_curves(ROOT / "collapse", "eval_return")
    flagged = sorted({row["seed"] for row in read_rows(ROOT / "collapse") if row.get("red_flag") == "collapse"})
    for seed in flagged:  # the seeds that collapsed (the run's 16 would hide them)
        ax.plot(steps, values[seed], marker="o", lw=1, label=f"collapse, seed {seed}")
    steps, values = load_curves(ROOT / "healthy", "eval_return")
    mean = seed_statistic(values)[0]
    ax.plot(steps, mean, color="black", lw=2, label="healthy (cartpole-fast), mean")
    ax.set(xlabel="env steps per seed", ylabel="greedy evaluation return", title="collapse (lr 0.05)")
    ax.legend(fontsize=7)
    return save_figure(fig, PLOTS / "red_flags.png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--plot-only", action="store_true", help="report and plot the runs as they are")
    args = parser.parse_args()
    for name in args.runs:
        if not args.plot_only:
            train(name, RUNS[name])
        print(doctor(name), flush=True)
    if set(RUNS) <= set(args.runs):
        print(f"wrote {figure()}")


if __name__ == "__main__":
    main()
