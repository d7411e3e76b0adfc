"""A/B of a benchmark script between two source trees, in one invocation, alternating.

Runs ``python TREE/benchmarks/SCRIPT ARGS`` with ``PYTHONPATH=TREE`` (so the script and every
process it starts import that tree's jaxdqn) for the base tree, then this one, ``--rounds`` times,
and prints each run's output under a heading. The base is usually the commit before a change,
checked out beside this one:

    git worktree add /tmp/base HEAD~1
    python benchmarks/ab.py --base /tmp/base --rounds 2 sps.py --peers --seeds 1 16
    python benchmarks/ab.py --base /tmp/base --rounds 2 replay.py --calls 300
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def run(tree: Path, script: str, args: list[str]) -> str:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        [sys.executable, str(tree / "benchmarks" / script), *args], env=env, capture_output=True, text=True, cwd=tree
    )
    if done.returncode != 0:
        return f"(failed, exit {done.returncode})\n{done.stderr[-2000:]}"
    return done.stdout


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--base", type=Path, required=True, help="the other source tree (e.g. a git worktree)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("script", help="a file in benchmarks/, e.g. sps.py")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="the script's own arguments")
    options = parser.parse_args()
    trees = {"base": options.base.resolve(), "this tree": HERE}
    for number in range(1, options.rounds + 1):
        for label, tree in trees.items():
            started = time.strftime("%H:%M:%S")
            output = run(tree, options.script, options.args)
            print(f"## round {number}, {label} ({tree}), started {started}\n\n{output}", flush=True)


if __name__ == "__main__":
    main()
