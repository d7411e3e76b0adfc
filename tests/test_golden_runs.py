"""Short runs of the cartpole, cartpole-per, cartpole-fast and minatar presets log exactly the
rows recorded in ``tests/golden/`` (``tests/golden_runs.py``): what a run computes does not move
when the library's code is reorganised.

Bit-for-bit equality holds for the machine and versions the files were recorded with
(``tests/golden/machine.json``): XLA and numba compile for the CPU's instruction set, which can
change the order of float sums. Elsewhere the rows' steps, seeds and names, and every row before
learning starts (acting from the initial parameters), must still match, and the bitwise check
says why it cannot be made.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from filelock import FileLock
from golden_runs import GOLDEN, RUNS, SINGLE_THREAD, machine

from jaxdqn.presets import get_preset


def read_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="session")
def runs(tmp_path_factory) -> Path:
    """The four runs, made once per session: under pytest-xdist the workers share one folder (the
    parent of their temporary folders, new for each session) and the first to take the lock makes
    the runs there."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared / "golden-runs"
    with FileLock(str(shared / "golden-runs.lock")):
        if not (out / "done").exists():
            env = {**os.environ, "XLA_FLAGS": SINGLE_THREAD, "JAXDQN_COMPILATION_CACHE": "off"}
            script = Path(__file__).resolve().parent / "golden_runs.py"
            command = [sys.executable, str(script), str(out)]
            result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
            assert result.returncode == 0, result.stderr[-3000:]
            (out / "done").touch()
    return out


@pytest.mark.parametrize("preset", list(RUNS))
def test_rows_have_the_recorded_steps_seeds_and_names(runs, preset):
    got, want = read_rows(runs / preset / "metrics.jsonl"), read_rows(GOLDEN / f"{preset}.jsonl")
    assert len(want) > 20
    assert [(r["step"], r["seed"], sorted(r)) for r in got] == [(r["step"], r["seed"], sorted(r)) for r in want]


@pytest.mark.parametrize("preset", list(RUNS))
def test_rows_before_learning_starts_are_the_recorded_ones(runs, preset):
    learning_starts = get_preset(preset).loop.learning_starts
    got, want = read_rows(runs / preset / "metrics.jsonl"), read_rows(GOLDEN / f"{preset}.jsonl")
    early = [row for row in want if row["step"] <= learning_starts]
    assert len(early) >= 10
    assert got[: len(early)] == early


@pytest.mark.parametrize("preset", list(RUNS))
def test_rows_are_the_recorded_ones_bit_for_bit(runs, preset):
    recorded = json.loads((GOLDEN / "machine.json").read_text())
    here = machine()
    if here != recorded:
        differ = {k: (recorded.get(k), here.get(k)) for k in here if here.get(k) != recorded.get(k)}
        pytest.skip(f"the golden rows were recorded on another machine or versions (recorded, here): {differ}")
    got, want = read_rows(runs / preset / "metrics.jsonl"), read_rows(GOLDEN / f"{preset}.jsonl")
    assert any("loss" in row for row in want) and any("eval_return" in row for row in want)
    mismatch = next((i for i, (g, w) in enumerate(zip(got, want, strict=True)) if g != w), None)
    assert mismatch is None, f"row {mismatch}: got {got[mismatch]}, recorded {want[mismatch]}"
