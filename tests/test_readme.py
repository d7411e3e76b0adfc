import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"
TRAIN_COMMAND = "python -m pip install -e . && jaxdqn train --preset cartpole-fast --out runs/quick"
TEST_INSTALL = 'python -m pip install -e ".[test]"'
# the modules of the optional extras (pyproject.toml): a base install has none of them
EXTRA_MODULES = ["matplotlib", "pandas", "tensorboardX", "moviepy", "pygame", "Box2D", "minatar", "ale_py", "cv2"]


def test_readme_first_screen_commands():
    """The first block: the base install and a short run, then the tests exactly as CI runs them
    (``.ci/run``'s first ``python -m pytest`` line), after the install of the test extra that CI
    makes too."""
    text = README.read_text()
    first_block = re.search(r"```bash\n(.*?)```", text, re.S).group(1).splitlines()
    assert TRAIN_COMMAND in first_block
    ci_lines = (README.parent / ".ci" / "run").read_text().splitlines()
    ci_test_command = next(line for line in ci_lines if line.startswith("python -m pytest"))  # the first stage's
    assert ci_test_command in first_block
    assert TEST_INSTALL in first_block[: first_block.index(ci_test_command)]
    ci_install = next(line for line in ci_lines if line.startswith("python -m pip install") and ".[" in line)
    assert ci_install.replace(" --quiet", "") == TEST_INSTALL
    assert ci_lines.index(ci_install) < ci_lines.index(ci_test_command)


BASE_ONLY = f"""
import importlib.abc, sys
class Extras(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {EXTRA_MODULES!r}:
            raise ModuleNotFoundError(f"{{name}} comes with an extra")
sys.meta_path.insert(0, Extras())
try:
    import matplotlib
    sys.exit("the extras are importable")
except ModuleNotFoundError:
    pass
from jaxdqn import cli
sys.exit(cli.main(sys.argv[1:]))
"""


def test_the_first_run_needs_no_extra(tmp_path):
    """The README's first run (``cartpole-fast``, short here) with every extra's modules unimportable."""
    flags = ["--num-seeds", "1", "--total-steps", "600", "--loop.learning-starts", "300", "--loop.eval-episodes", "1"]
    argv = [sys.executable, "-c", BASE_ONLY, "train", "--preset", "cartpole-fast", *flags, "--out", str(tmp_path)]
    done = subprocess.run(argv, capture_output=True, text=True, env={**os.environ, "JAXDQN_COMPILATION_CACHE": "off"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "summary.json").is_file() and (tmp_path / "checkpoints").is_dir()


def test_readme_library_snippet_runs():
    snippet = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[1]
    scope: dict = {}
    exec(snippet, scope)
    assert scope["priority"].shape == (32,) and bool((scope["priority"] >= 0).all())
    assert all(np.isfinite(float(v)) for v in scope["metrics"].values())
