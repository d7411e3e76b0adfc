"""The repository holds sources, not what running them leaves behind."""

import fnmatch
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GENERATED = [".coverage", ".coverage.*", "*.pyc", "*.nbi", "*.nbc", ".hypothesis/*", ".pytest_cache/*"]


def test_no_generated_file_is_tracked_and_gitignore_keeps_them_out():
    ignored = (ROOT / ".gitignore").read_text().split()
    assert ".coverage" in ignored and ".hypothesis/" in ignored and "__pycache__/" in ignored
    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.fail(f"git ls-files failed in {ROOT}: {listed.stderr}")
    tracked = listed.stdout.split()
    assert tracked, "the test runs from a checkout"
    assert not [path for path in tracked for pattern in GENERATED if fnmatch.fnmatch(path, pattern)]
