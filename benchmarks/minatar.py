"""MinAtar Breakout-v1 and SpaceInvaders-v1 with the ``minatar`` preset: 4 seeds, 1M steps each.

Each game runs ``jaxdqn train --preset minatar --env-id MinAtar/GAME`` in its own process into
``ROOT/GAME`` (default ``runs/minatar``); ``--presets minatar rainbow-minatar`` runs each preset
into ``ROOT/PRESET/GAME`` instead, and tables them side by side. The update is the cost here (batch 32 every step, about
1.5 ms per seed-update on 2 cores), so a game takes hours: a game whose folder holds checkpoints
but no ``summary.json`` is continued with ``jaxdqn train --resume``, and a finished one is kept,
so the script can be stopped and started again. Then prints final eval return (mean +- std, IQM;
epsilon 0.05, 10 episodes per seed), wall time and SPS, and saves one PNG per game;
``--plot-only`` reports unfinished runs too, from their latest evaluation.

    pip install -e ".[bench,minatar]"
    python benchmarks/minatar.py [--games Breakout-v1 SpaceInvaders-v1] [--root DIR] [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from returns import curves_png

from jaxdqn.host.metrics import iqm
from jaxdqn.host.runs import load_curves

GAMES = ("Breakout-v1", "SpaceInvaders-v1")


def train_game(game: str, out: Path, num_seeds: int, total_steps: int, preset: str = "minatar") -> None:
    """Train ``MinAtar/GAME`` into ``out``, continuing a run that was stopped."""
    if (out / "summary.json").exists():
        print(f"{out}: finished, kept", flush=True)
        return
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()):
        cmd = ["jaxdqn", "train", "--resume", str(out)]
    else:
        cmd = ["jaxdqn", "train", "--preset", preset, "--env-id", f"MinAtar/{game}"]
        cmd += ["--num-seeds", str(num_seeds), "--total-steps", str(total_steps), "--out", str(out)]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)


def plot(game: str, runs: dict[str, Path], num_seeds: int) -> Path:
    """One PNG of ``game``: training and evaluation curves of each preset's run."""
    lines = []
    for preset, run in runs.items():
        prefix = f"{preset}: " if len(runs) > 1 else ""
        lines.append((f"{prefix}training episodes", run, "episodic_return", 50_000))
        lines.append((f"{prefix}evaluation (epsilon 0.05)", run, "eval_return", None))
    title = f"MinAtar/{game}: {num_seeds} seeds, mean and 95% bootstrap CI"
    suffix = "" if list(runs) == ["minatar"] else "_" + "_".join(runs)
    return curves_png(lines, "episodic return", title, f"minatar_{game.split('-')[0].lower()}{suffix}")


def table_row(game: str, run: Path) -> str:
    """The game's row: from ``summary.json`` when finished, else (``running``) from the latest
    evaluation in its metrics."""
    if (run / "summary.json").exists():
        s = json.loads((run / "summary.json").read_text())
        stats = s["final_eval_return_stats"]
        return (
            f"| {game} | {s['num_seeds']} x {s['total_steps']:,} | {stats['mean']:.2f} +- {stats['std']:.2f} | "
            f"{stats['iqm']:.2f} | {s['wall_s']:.0f} | {s['sps']:,.0f} |"
        )
    steps, values = load_curves(run, "eval_return")
    last = values[:, -1]
    return (
        f"| {game} (running) | {values.shape[0]} x {steps[-1]:,} so far | {last.mean():.2f} +- {last.std():.2f} | "
        f"{iqm(last):.2f} | - | - |"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--games", nargs="+", default=list(GAMES), choices=GAMES)
    parser.add_argument("--presets", nargs="+", default=["minatar"])
    parser.add_argument("--root", type=Path, default=Path("runs/minatar"))
    parser.add_argument("--num-seeds", type=int, default=4)
    parser.add_argument("--total-steps", type=int, default=1_000_000)
    parser.add_argument("--plot-only", action="store_true", help="report and plot the runs as they are")
    args = parser.parse_args()

    def run_dir(preset: str, game: str) -> Path:
        return args.root / game if args.presets == ["minatar"] else args.root / preset / game

    if not args.plot_only:
        for game in args.games:
            for preset in args.presets:
                train_game(game, run_dir(preset, game), args.num_seeds, args.total_steps, preset)
    print("| preset | game | seeds x steps | final eval return (mean +- std) | IQM | wall (s) | SPS (all seeds) |")
    print("|---|---|---|---|---|---|---|")
    for game in args.games:
        runs = {preset: run_dir(preset, game) for preset in args.presets if run_dir(preset, game).is_dir()}
        for preset, run in runs.items():
            print(f"| {preset} " + table_row(game, run))
        print(f"  plot: {plot(game, runs, args.num_seeds)}")


if __name__ == "__main__":
    main()
