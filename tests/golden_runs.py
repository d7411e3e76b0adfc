"""Short runs of four presets whose ``metrics.jsonl`` files are held bit for bit to
``tests/golden/`` (``tests/test_golden_runs.py``): the refactors of the library must not change
what a run computes.

``python tests/golden_runs.py OUT`` runs them with ``jaxdqn.cli.main`` (two CPU devices, as
``jaxdqn train`` uses them) into ``OUT/<preset>/``; run it under the single-thread XLA flags
(``SINGLE_THREAD``), which make a run repeatable bit for bit. ``--record`` also copies each
``metrics.jsonl`` to ``tests/golden/<preset>.jsonl`` and writes the machine and versions they
were recorded with to ``tests/golden/machine.json``.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import shutil
import sys
from pathlib import Path

SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
GOLDEN = Path(__file__).resolve().parent / "golden"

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
}
VERSIONED = ("jax", "jaxlib", "numpy", "numba", "flax", "optax", "gymnasium", "minatar")


def machine() -> dict:
    """What a bit-for-bit comparison depends on besides the code: the CPU (XLA and numba compile
    for its instruction set, which can change the order of float sums) and the versions."""
    model = ""
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    versions = {name: importlib.metadata.version(name) for name in VERSIONED}
    return {"machine": platform.machine(), "cpu": model, "versions": versions}


def main(out: Path, record: bool) -> None:
    from jaxdqn.cli import main as cli

    for preset, flags in RUNS.items():
        run_dir = out / preset
        code = cli(["train", "--preset", preset, *flags, "--out", str(run_dir)])
        if code != 0:
            raise SystemExit(f"jaxdqn train --preset {preset} failed with exit code {code}")
        if record:
            shutil.copy(run_dir / "metrics.jsonl", GOLDEN / f"{preset}.jsonl")
    if record:
        (GOLDEN / "machine.json").write_text(json.dumps(machine(), indent=2) + "\n")


if __name__ == "__main__":
    if os.environ.get("XLA_FLAGS") != SINGLE_THREAD:
        raise SystemExit(f"run under XLA_FLAGS={SINGLE_THREAD!r}")
    main(Path(sys.argv[1]), record="--record" in sys.argv[2:])
