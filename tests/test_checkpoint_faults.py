"""The two faults a long run meets, and what jaxdqn says about them.

- The disk fills during a run: the run stops with one line naming the checkpoint being written,
  that the disk is full, the newest complete checkpoint and the ``--resume`` command; the
  half-written checkpoint never becomes the latest, and the resumed run ends as the run that was
  never interrupted. On a real full disk (a small tmpfs, where one can be mounted) and with the
  failure injected at the write.
- The newest checkpoint is damaged (one file truncated): resuming and evaluating report it by
  step and path and go on from the newest intact one; they refuse only when none is intact.
"""

import errno
import json
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import envs_for_tests
import numpy as np
import pytest
from envs_for_tests import counting_config
from flat import flat

from jaxdqn import cli
from jaxdqn.host import checkpoint
from jaxdqn.host.checkpoint import RunCheckpoints, checkpoint_dir
from jaxdqn.host.evaluation import evaluate_run
from jaxdqn.host.faults import RunFault, disk_is_full
from jaxdqn.host.training import resume, train

envs_for_tests.register()


def config(out: Path, **kwargs):
    """The counting env's tiny run with a checkpoint every 100 of its 300 steps, all kept."""
    return counting_config(out=str(out), checkpoint_every=100, checkpoint_keep=5, **kwargs)


def rows_of(run: Path) -> list[dict]:
    """Every row of ``run/metrics.jsonl``, each of which must parse."""
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def complete_steps(run: Path) -> list[int]:
    return sorted(int(p.name) for p in checkpoint_dir(run).iterdir() if p.name.isdigit())


def resume_advice(run: Path) -> str:
    advice = "free space on that disk, then continue with: jaxdqn train --resume"
    return f"the newest complete checkpoint is 200; {advice} {run}"


def params_at_end(result) -> np.ndarray:
    return flat(result.state.agent.params)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The 300 steps run whole, the reference of every resumed run here."""
    return params_at_end(train(config(tmp_path_factory.mktemp("whole") / "run"), progress=False))


def fail_saves_after(monkeypatch, saves: int, error: Exception, *, when: str) -> None:
    """Make the write of every checkpoint after the first ``saves`` fail with ``error``: raised
    by the save call itself (``when="save"``), or, as an asynchronous save fails, by the wait
    for it (``when="wait"``). Nothing of the failing checkpoint is written."""
    original_save = RunCheckpoints.save
    count = {"saves": 0}

    def save(self, step, *args):
        def failing(*_, **__):
            raise error

        def failing_later(*_, **__):
            self.manager.wait_until_finished = failing

        count["saves"] += 1
        if count["saves"] > saves:
            self.manager.save = failing if when == "save" else failing_later
        original_save(self, step, *args)

    monkeypatch.setattr(RunCheckpoints, "save", save)


@pytest.mark.parametrize("when", ["save", "wait"])
def test_a_save_that_fails_for_lack_of_space_says_so_and_the_run_resumes(tmp_path, monkeypatch, uninterrupted, when):
    run = tmp_path / "run"
    fail_saves_after(monkeypatch, 2, OSError(errno.ENOSPC, "No space left on device"), when=when)
    with pytest.raises(RunFault) as stopped:
        train(config(run), progress=False)
    message = str(stopped.value)
    assert "\n" not in message
    assert message.startswith(f"the disk is full: checkpoint 300 could not be written to {checkpoint_dir(run) / '300'}")
    assert message.endswith(resume_advice(run))
    assert complete_steps(run) == [100, 200]  # the half-written one is not the latest
    monkeypatch.undo()
    resumed = resume(run, progress=False)
    np.testing.assert_array_equal(params_at_end(resumed), uninterrupted)
    assert max(row["step"] for row in rows_of(run)) == 300


def test_any_other_save_error_is_named_the_same_way(tmp_path, monkeypatch):
    run = tmp_path / "run"
    fail_saves_after(monkeypatch, 1, PermissionError(errno.EACCES, "Permission denied"), when="save")
    with pytest.raises(RunFault) as stopped:
        train(config(run), progress=False)
    assert str(stopped.value) == (
        f"checkpoint 200 could not be written to {checkpoint_dir(run) / '200'} (PermissionError: [Errno 13] "
        f"Permission denied); the newest complete checkpoint is 100; continue with: jaxdqn train --resume {run}"
    )


def test_a_first_save_that_fails_says_no_checkpoint_is_complete(tmp_path, monkeypatch):
    run = tmp_path / "run"
    fail_saves_after(monkeypatch, 0, OSError(errno.ENOSPC, "No space left on device"), when="save")
    with pytest.raises(RunFault, match="no checkpoint is complete, so the run cannot be resumed: start it again"):
        train(config(run), progress=False)


def test_the_messages_of_a_full_disk_are_recognised():
    tensorstore = ValueError(
        'RESOURCE_EXHAUSTED: Error writing "hyper/0.0" in OCDBT database at local file "/x/": Failed to write '
        "165569 bytes to file 11: No space left on device [os_error_code='28']"
    )
    assert disk_is_full(tensorstore) and disk_is_full(OSError(errno.ENOSPC, "full"))
    try:
        try:
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
        except OSError as quota:
            raise RuntimeError("wrapped") from quota
    except RuntimeError as wrapped:
        assert disk_is_full(wrapped)
    assert not disk_is_full(ValueError("DATA_LOSS: Error reading")) and not disk_is_full(PermissionError(13, "no"))


def mount_tmpfs(where: Path, size: str) -> None:
    """A tmpfs of ``size`` at ``where``, or skip naming why it cannot be mounted here."""
    where.mkdir(parents=True)
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("a tmpfs needs root and mount; the fault injected at the write covers the failure")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()}); the injected fault covers it")


def fill(disk: Path, leave: int) -> Path:
    """Fill the file system of ``disk`` with one file, leaving about ``leave`` bytes free."""
    filler = disk / f"filler-{uuid.uuid4().hex}"
    free = shutil.disk_usage(disk).free
    with open(filler, "wb") as file:
        file.write(b"\0" * max(0, free - leave))
    return filler


def test_a_real_full_disk_stops_the_run_saying_so_and_the_run_resumes(tmp_path, monkeypatch, uninterrupted):
    disk = tmp_path / "disk"
    mount_tmpfs(disk, "16m")
    try:
        run, fillers = disk / "run", []
        original_save = RunCheckpoints.save

        def save_then_fill(self, step, *args):  # after checkpoint 200 is complete, the disk fills
            original_save(self, step, *args)
            if step == 200:
                self.finish()
                fillers.append(fill(disk, leave=48 * 1024))  # room for the rows, not for a checkpoint

        monkeypatch.setattr(RunCheckpoints, "save", save_then_fill)
        with pytest.raises(RunFault) as stopped:
            train(config(run), progress=False)
        message = str(stopped.value)
        assert message.startswith("the disk is full: ") and "\n" not in message
        assert "checkpoint 300" in message  # being written, whether it or a row of metrics.jsonl failed first
        assert message.endswith(resume_advice(run))
        assert complete_steps(run) == [100, 200]
        monkeypatch.undo()
        fillers[0].unlink()  # space freed
        resumed = resume(run, progress=False)
        np.testing.assert_array_equal(params_at_end(resumed), uninterrupted)
        assert max(row["step"] for row in rows_of(run)) == 300
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def damage(run: Path, step: int, relative: str | None = None) -> Path:
    """Truncate one file of checkpoint ``step`` to half: ``relative`` to its folder, or the
    largest data file of its training state (the replay's storage)."""
    folder = checkpoint_dir(run) / str(step)
    if relative is None:
        target = max((folder / "train_state").rglob("d/*"), key=lambda path: path.stat().st_size)
    else:
        target = folder / relative
    target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    return target


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A run with checkpoints 100, 200 and 300, copied afresh for each test."""
    run = tmp_path_factory.mktemp("saved") / "run"
    train(config(run), progress=False)
    return run


@pytest.fixture
def run_copy(saved_run, tmp_path) -> Path:
    shutil.copytree(saved_run, tmp_path / "run")
    return tmp_path / "run"


def resumed_from(run: Path, step: int, tmp_path: Path) -> np.ndarray:
    """The parameters of ``run`` resumed from its intact checkpoint ``step`` to 400 steps."""
    reference = tmp_path / f"from-{step}"
    shutil.copytree(run, reference)
    for later in complete_steps(reference):
        if later > step:
            shutil.rmtree(checkpoint_dir(reference) / str(later))
    return params_at_end(resume(reference, total_steps=400, progress=False))


@pytest.mark.parametrize("damaged", ["meta/metadata", None], ids=["its-meta", "its-replay-data"])
def test_resume_goes_on_from_the_newest_intact_checkpoint_naming_the_damaged_one(run_copy, tmp_path, damaged):
    expected = resumed_from(run_copy, 200, tmp_path)
    damage(run_copy, 300, damaged)
    where = checkpoint_dir(run_copy) / "300"
    with pytest.warns(
        UserWarning, match=rf"checkpoint 300 at {where} cannot be read \(.*\): continuing from checkpoint 200"
    ):
        result = resume(run_copy, total_steps=400, progress=False)
    np.testing.assert_array_equal(params_at_end(result), expected)
    rows = rows_of(run_copy)
    assert max(row["step"] for row in rows) == 400


def test_resume_refuses_only_when_no_checkpoint_is_intact(run_copy, capsys):
    for step in complete_steps(run_copy):
        damage(run_copy, step, "meta/metadata")
    with pytest.raises(
        RunFault, match=rf"no checkpoint of {run_copy} can be read: checkpoint 300 at .* cannot be read"
    ):
        resume(run_copy, total_steps=400, progress=False)
    assert cli.main(["train", "--resume", str(run_copy), "--total-steps", "400"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"jaxdqn train: error: no checkpoint of {run_copy} can be read: checkpoint 300 at")


def test_evaluation_goes_on_from_the_newest_intact_checkpoint_or_names_the_one_asked_for(run_copy):
    damage(run_copy, 300, "agent/_METADATA")
    with pytest.warns(UserWarning, match="checkpoint 300 at .* cannot be read .*: continuing from checkpoint 200"):
        assert evaluate_run(run_copy, episodes=1)["step"] == 200
    with pytest.raises(
        RunFault, match=r"checkpoint 300 at .* cannot be read \(.*\); the other saved checkpoints: \[100, 200\]"
    ):
        evaluate_run(run_copy, episodes=1, checkpoint=300)
    assert evaluate_run(run_copy, episodes=1, checkpoint=100)["step"] == 100


def test_a_checkpoint_of_another_version_is_refused_not_skipped(run_copy, monkeypatch):
    later = (*checkpoint.TrainState._fields, "a_later_field")  # as if this version had one more state field
    monkeypatch.setattr(checkpoint, "TrainState", type("LaterTrainState", (tuple,), {"_fields": later}))
    with pytest.raises(checkpoint.OtherVersion, match=r"checkpoint 300 .* written by another version"):
        resume(run_copy, total_steps=400, progress=False)
