"""Short runs of the cartpole, cartpole-per, cartpole-fast and minatar presets against the rows
recorded in ``tests/golden/`` (``tests/golden_runs.py``).

Bit-for-bit equality of the rows holds only where this machine's fingerprint (CPU, instruction
set, versions) is the recorded one: elsewhere that check skips, naming the difference. What is
the same on every machine is checked everywhere: every row before learning starts (acting from
the initial parameters), and the steps, seeds and fields of the rows written on a schedule (logs
and evaluations). Episode rows after learning starts are not: once the floats differ in the last
bit, episodes end at other steps. A refactor is checked against its base commit on one machine
with ``python tests/golden_runs.py compare``.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from filelock import FileLock
from golden_runs import GOLDEN, RUNS, fingerprint, fingerprint_difference, first_difference, read_rows

from jaxdqn.presets import get_preset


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
            script = Path(__file__).resolve().parent / "golden_runs.py"
            result = subprocess.run([sys.executable, str(script), "run", str(out)], capture_output=True, text=True)
            assert result.returncode == 0, result.stderr[-3000:]
            (out / "done").touch()
    return out


def scheduled(rows: list[dict]) -> list[tuple]:
    """``(step, seed, fields)`` of the log and evaluation rows, which are written at fixed steps
    whatever the floats (episode rows are written where episodes end)."""
    return [(r["step"], r["seed"], sorted(r)) for r in rows if "episodic_return" not in r]


@pytest.mark.parametrize("preset", list(RUNS))
def test_scheduled_rows_have_the_recorded_steps_seeds_and_fields(runs, preset):
    got, want = read_rows(runs / preset / "metrics.jsonl"), read_rows(GOLDEN / f"{preset}.jsonl")
    assert any("loss" in row for row in want) and any("eval_return" in row for row in want)
    assert scheduled(got) == scheduled(want)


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
    differ = fingerprint_difference(recorded, fingerprint())
    if differ:
        pytest.skip(
            f"bitwise equality holds only on the recorded machine and versions; here differ (recorded, here): "
            f"{differ}. Re-record with python tests/golden_runs.py record, or check a refactor with "
            "python tests/golden_runs.py compare BASE"
        )
    got, want = read_rows(runs / preset / "metrics.jsonl"), read_rows(GOLDEN / f"{preset}.jsonl")
    assert first_difference(got, want) is None, first_difference(got, want)


def test_a_one_ulp_change_is_a_difference_and_an_equal_copy_is_not():
    rows = [{"step": 10, "seed": 0, "loss": 0.1}, {"step": 20, "seed": 0, "loss": 1.4794179201126099}]
    nudged = json.loads(json.dumps(rows))
    nudged[1]["loss"] = float(np.nextafter(rows[1]["loss"], 2.0))
    assert first_difference(json.loads(json.dumps(rows)), rows) is None  # written and read back
    assert first_difference(nudged, rows).startswith("row 1 (step 20, seed 0) differs in loss")
    assert first_difference(rows[:1], rows) == "1 rows against 2"


def test_the_fingerprint_names_the_instruction_set_that_differs():
    here = fingerprint()
    assert here["llvm_cpu"] and here["versions"]["jax"]
    other = {**here, "llvm_cpu": "haswell", "cpu_flags": [f for f in here["cpu_flags"] if not f.startswith("avx512")]}
    differ = fingerprint_difference(other, here)
    assert differ["llvm_cpu"] == ("haswell", here["llvm_cpu"])
    assert differ.get("cpu_flags", ([], []))[0] == []  # nothing only the recording had
    assert fingerprint_difference(here, here) == {}
