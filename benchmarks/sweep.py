"""A hyperparameter sweep in one process against one process per run, same machine, same run.

A 3 x 3 grid (learning rate x gamma) x 4 seeds of the ``cartpole`` preset (``--steps`` env steps
per member, evaluation only at the end), three ways:

1. ``jaxdqn sweep --grid lr=... gamma=... --num-seeds 4``: all 36 members in one process;
2. 36 processes ``jaxdqn train --num-seeds 1 --seed ...`` with each setting, one after another;
3. the same 36 processes, 2 at a time (the machine's 2 cores).

Each way is timed end to end, process start-up and compilation included; the ratio is the wall
time of the per-run ways over the sweep's.

    python benchmarks/sweep.py [--steps 20000]
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LEARNING_RATES = ["1e-4", "2.5e-4", "1e-3"]
GAMMAS = ["0.95", "0.98", "0.99"]
SEEDS = 4


def common_flags(steps: int) -> list[str]:
    return ["--preset", "cartpole", "--total-steps", str(steps), "--loop.eval-every", "0"]


def jaxdqn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "jaxdqn.cli", *args], stdout=subprocess.DEVNULL)


def timed(commands: list[list[str]], parallel: int) -> float:
    """Wall time of running ``commands`` with at most ``parallel`` at once."""
    start, running = time.perf_counter(), []
    for args in commands:
        if len(running) == parallel:
            running.pop(0).wait()
        running.append(jaxdqn(args))
    for process in running:
        if process.wait() != 0:
            raise RuntimeError("a run failed")
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()
    flags = common_flags(args.steps)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        grid = ["--grid", f"lr={','.join(LEARNING_RATES)}", f"gamma={','.join(GAMMAS)}"]
        sweep = [["sweep", *flags, "--num-seeds", str(SEEDS), "--out", str(out / "sweep"), *grid]]
        settings = [(lr, gamma, seed) for lr in LEARNING_RATES for gamma in GAMMAS for seed in range(SEEDS)]

        def runs(tag: str) -> list[list[str]]:
            return [
                [
                    "train",
                    *flags,
                    "--num-seeds",
                    "1",
                    "--seed",
                    str(1 + seed),
                    "--optim.learning-rate",
                    lr,
                    "--replay.gamma",
                    gamma,
                    "--out",
                    str(out / f"{tag}-{lr}-{gamma}-{seed}"),
                ]
                for lr, gamma, seed in settings
            ]

        walls = {"sweep, one process": timed(sweep, 1)}
        walls["one process per run, sequential"] = timed(runs("sequential"), 1)
        walls["one process per run, 2 at a time"] = timed(runs("parallel"), 2)
    members = len(LEARNING_RATES) * len(GAMMAS) * SEEDS
    print(f"machine: {platform.machine()}, {members} members x {args.steps:,} env steps, cartpole preset")
    print("| how | wall (s) | member-steps/s | wall / sweep's |")
    print("|---|---|---|---|")
    base = walls["sweep, one process"]
    for how, wall in walls.items():
        print(f"| {how} | {wall:.1f} | {members * args.steps / wall:,.0f} | {wall / base:.2f}x |")


if __name__ == "__main__":
    main()
