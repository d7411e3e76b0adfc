"""Short runs of five presets, the guard of a refactor: what a run computes must not move when the
library's code is reorganised.

Bitwise equality of float results holds only on one machine: XLA and numba compile for the CPU's
instruction set and dispatch kernels at run time, so the order of float sums differs between CPUs
of one model name (no flag that caps the instruction set removes that). So there are two checks.

- **Relative** (the one to run for a refactor): ``python tests/golden_runs.py compare [BASE]``
  checks out ``BASE`` (a git revision, default ``HEAD``) in a temporary worktree, makes the runs
  with its jaxdqn and then with this tree's, on this machine in one invocation, and compares the
  ``metrics.jsonl`` rows bit for bit. Exit status 0: identical; 1: the first differing row of each
  preset is printed.
- **Keyed**: ``tests/golden/`` holds the rows of one recording and its fingerprint
  (``fingerprint()``: CPU, instruction set, versions). ``tests/test_golden_runs.py`` holds this
  tree to them bit for bit where the fingerprint matches, and skips naming the difference
  elsewhere; ``python tests/golden_runs.py record`` re-records them on this machine.

``python tests/golden_runs.py run OUT`` only makes the runs into ``OUT/<preset>/``. Every mode runs
under the single-thread XLA flags (``SINGLE_THREAD``, set here before JAX is imported), which make a
run repeatable bit for bit, and with the compilation cache off.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
GOLDEN = Path(__file__).resolve().parent / "golden"
REPOSITORY = Path(__file__).resolve().parents[1]

# preset -> the flags that make it short: a few thousand env steps past learning start, with
# logs, evaluations and (for cartpole-fast) the 8 members sharded over both CPU devices
RUNS: dict[str, list[str]] = {
    "cartpole": [
        "--num-seeds",
        "2",
        "--total-steps",
        "13000",
        "--loop.log-every",
        "1000",
        "--loop.eval-every",
        "6500",
        "--loop.eval-episodes",
        "2",
    ],
    "cartpole-per": [
        "--num-seeds",
        "2",
        "--total-steps",
        "4000",
        "--loop.log-every",
        "500",
        "--loop.eval-every",
        "2000",
        "--loop.eval-episodes",
        "2",
    ],
    "cartpole-fast": [
        "--num-seeds",
        "8",
        "--total-steps",
        "3000",
        "--loop.log-every",
        "500",
        "--loop.eval-every",
        "1500",
        "--loop.eval-episodes",
        "2",
    ],
    "minatar": [
        "--num-seeds",
        "1",
        "--total-steps",
        "6500",
        "--replay.capacity",
        "10000",
        "--loop.log-every",
        "500",
        "--loop.eval-every",
        "3250",
        "--loop.eval-episodes",
        "1",
    ],
    "rainbow-minatar": [  # noisy layers, C51, dueling, double, 3-step returns and prioritised replay
        "--num-seeds",
        "2",
        "--total-steps",
        "3000",
        "--replay.capacity",
        "5000",
        "--loop.log-every",
        "500",
        "--loop.eval-every",
        "1500",
        "--loop.eval-episodes",
        "1",
    ],
}
VERSIONED = ("jax", "jaxlib", "numpy", "numba", "flax", "optax", "gymnasium", "minatar")
# /proc/cpuinfo flags of the vector instruction families, the ones XLA, oneDNN and numba pick kernels by
VECTOR_FLAG_PREFIXES = ("sse", "ssse", "avx", "fma", "f16c", "amx", "vaes", "vpclmul", "gfni", "bmi")


def cpuinfo_field(name: str) -> str:
    """The value of the first ``name`` line of ``/proc/cpuinfo``; ``""`` where there is none."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    line = next((line for line in lines if line.split(":", 1)[0].strip() == name), "")
    return line.split(":", 1)[-1].strip()


def fingerprint() -> dict:
    """What a bit-for-bit comparison with recorded rows depends on besides the code: the CPU's
    model, LLVM's name for its microarchitecture (what XLA and numba compile for), its vector
    instruction-set flags, and the versions of the libraries that compute."""
    import llvmlite.binding

    flags = cpuinfo_field("flags").split()
    return {
        "machine": platform.machine(),
        "cpu": cpuinfo_field("model name"),
        "llvm_cpu": llvmlite.binding.get_host_cpu_name(),
        "cpu_flags": sorted(flag for flag in flags if flag.startswith(VECTOR_FLAG_PREFIXES)),
        "versions": {name: importlib.metadata.version(name) for name in VERSIONED},
    }


def fingerprint_difference(recorded: dict, here: dict) -> dict:
    """``{key: (recorded, here)}`` for every entry that differs (the flags as the ones only one
    side has)."""
    differ = {}
    for key in sorted(set(recorded) | set(here)):
        if recorded.get(key) == here.get(key):
            continue
        if key == "cpu_flags":
            old, new = set(recorded.get(key) or []), set(here.get(key) or [])
            differ[key] = (sorted(old - new), sorted(new - old))
        else:
            differ[key] = (recorded.get(key), here.get(key))
    return differ


def read_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def first_difference(got: list[dict], want: list[dict]) -> str | None:
    """``None`` where the two row lists are equal bit for bit (floats compared as written, all
    17 significant digits), else a line naming the first row that differs and its fields."""
    for index, (g, w) in enumerate(zip(got, want)):
        if g != w:
            fields = sorted(k for k in set(g) | set(w) if g.get(k) != w.get(k))
            shown = ", ".join(f"{k}: {g.get(k)!r} against {w.get(k)!r}" for k in fields)
            return f"row {index} (step {w.get('step')}, seed {w.get('seed')}) differs in {shown}"
    if len(got) != len(want):
        return f"{len(got)} rows against {len(want)}"
    return None


def make_runs(out: Path) -> None:
    """The runs into ``out/<preset>/`` with ``jaxdqn.cli.main`` (two CPU devices, as
    ``jaxdqn train`` uses them), with whichever jaxdqn ``sys.path`` finds."""
    from jaxdqn.cli import main as cli

    for preset, flags in RUNS.items():
        code = cli(["train", "--preset", preset, *flags, "--out", str(out / preset)])
        if code != 0:
            raise SystemExit(f"jaxdqn train --preset {preset} failed with exit code {code}")


def runs_of_tree(tree: Path, out: Path) -> None:
    """``make_runs(out)`` in a fresh process that imports the jaxdqn of source tree ``tree``
    (``PYTHONPATH`` comes before the editable install)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "XLA_FLAGS": SINGLE_THREAD, "JAXDQN_COMPILATION_CACHE": "off"}
    command = [sys.executable, str(Path(__file__).resolve()), "run", str(out)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, cwd=tree)
    if done.returncode != 0:
        raise SystemExit(f"the runs of {tree} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")


def compare(base: str) -> int:
    """The relative check: the runs of revision ``base`` and of this tree, on this machine, bit
    for bit; prints one line per preset and returns the exit status."""
    with tempfile.TemporaryDirectory(prefix="jaxdqn-compare-") as tmp:
        worktree, work = Path(tmp) / "base", Path(tmp)
        subprocess.run(["git", "worktree", "add", "--detach", str(worktree), base], cwd=REPOSITORY, check=True)
        try:
            commit = subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], cwd=worktree, check=True, capture_output=True, text=True
            ).stdout.strip()
            print(f"runs of {base} ({commit}) ...", flush=True)
            runs_of_tree(worktree, work / "base-runs")
            print(f"runs of this tree ({REPOSITORY}) ...", flush=True)
            runs_of_tree(REPOSITORY, work / "tree-runs")
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPOSITORY, check=False)
        failed = 0
        for preset in RUNS:
            got = read_rows(work / "tree-runs" / preset / "metrics.jsonl")
            want = read_rows(work / "base-runs" / preset / "metrics.jsonl")
            difference = first_difference(got, want)
            failed += difference is not None
            print(f"{preset}: " + (f"identical ({len(got)} rows)" if difference is None else difference))
    print("the tree computes what the base computes" if not failed else f"{failed} of {len(RUNS)} presets differ")
    return int(failed > 0)


def record() -> None:
    """Re-record ``tests/golden/`` on this machine: the rows and their fingerprint."""
    with tempfile.TemporaryDirectory(prefix="jaxdqn-record-") as tmp:
        runs_of_tree(REPOSITORY, Path(tmp))
        for preset in RUNS:
            shutil.copy(Path(tmp) / preset / "metrics.jsonl", GOLDEN / f"{preset}.jsonl")
    (GOLDEN / "machine.json").write_text(json.dumps(fingerprint(), indent=2) + "\n")
    print(f"recorded {', '.join(RUNS)} into {GOLDEN} on {fingerprint()['llvm_cpu']}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python tests/golden_runs.py", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("run", help="make the runs into OUT/<preset>/").add_argument("out", type=Path)
    compare_parser = commands.add_parser("compare", help="the runs of BASE and of this tree, bit for bit")
    compare_parser.add_argument("base", nargs="?", default="HEAD", help="a git revision (default HEAD)")
    commands.add_parser("record", help="re-record tests/golden/ and its fingerprint on this machine")
    args = parser.parse_args(argv)
    if args.command == "run":
        os.environ.update(XLA_FLAGS=SINGLE_THREAD, JAXDQN_COMPILATION_CACHE="off")  # before JAX is imported
        make_runs(args.out)
        return 0
    if args.command == "compare":
        return compare(args.base)
    record()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
