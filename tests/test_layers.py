"""The layer rules of the design as tests: the pure core stays free of host packages, only
``core`` jits, and the agent never imports the replay."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxdqn"
PURE_CORE = ["config", "types", "networks", "targets", "policy", "sum_tree", "replay", "agent", "host_acting", "core"]
HOST_PACKAGES = ["gymnasium", "orbax", "matplotlib"]

BLOCKER = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {blocked!r}:
            raise ImportError(f"blocked host package {{name}}")
sys.meta_path.insert(0, Block())
import importlib
for module in {modules!r}:
    importlib.import_module("jaxdqn." + module)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in {blocked!r})
print("loaded:", loaded)
"""


def imports_of(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def test_pure_core_imports_with_host_packages_blocked():
    code = BLOCKER.format(blocked=HOST_PACKAGES, modules=PURE_CORE)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "loaded: []" in result.stdout


def test_the_blocker_does_block_a_host_module():
    code = BLOCKER.format(blocked=HOST_PACKAGES, modules=["envs"])
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode != 0 and "blocked host package gymnasium" in result.stderr


@pytest.mark.parametrize("module", PURE_CORE)
def test_pure_core_modules_name_no_host_package(module):
    imported = imports_of(PACKAGE / f"{module}.py")
    assert not {name for name in imported if name.split(".")[0] in HOST_PACKAGES}


def calls_jit(path: Path) -> list[int]:
    """Lines that call or reference ``jax.jit`` / a bare ``jit`` imported from jax."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr in ("jit", "pmap") and getattr(node.value, "id", "") == "jax":
            lines.append(node.lineno)
        if isinstance(node, ast.ImportFrom) and node.module == "jax" and any(a.name == "jit" for a in node.names):
            lines.append(node.lineno)
    return lines


def test_only_core_calls_jax_jit():
    offenders = {p.name: calls_jit(p) for p in PACKAGE.glob("*.py") if p.name != "core.py" and calls_jit(p)}
    assert offenders == {}
    assert calls_jit(PACKAGE / "core.py"), "the check must see core's own jit calls"


def test_agent_does_not_import_replay():
    imported = imports_of(PACKAGE / "agent.py")
    assert not {name for name in imported if "replay" in name}
    assert "jaxdqn.targets" in imported or "jaxdqn" in imported  # the parser does see its imports
