import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_first_screen_commands():
    text = README.read_text()
    first_block = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    assert 'python -m pip install -e ".[test]" && jaxdqn train --preset cartpole-fast' in first_block
    ci_lines = (README.parent / ".ci" / "run").read_text().splitlines()
    ci_test_command = next(line for line in ci_lines if line.startswith("python -m pytest"))  # the first stage's
    assert ci_test_command in first_block.splitlines()


def test_readme_library_snippet_runs():
    snippet = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[1]
    scope: dict = {}
    exec(snippet, scope)
    assert scope["priority"].shape == (32,) and bool((scope["priority"] >= 0).all())
    assert all(np.isfinite(float(v)) for v in scope["metrics"].values())
