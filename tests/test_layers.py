"""The layer rules of the design as tests.

The package has four layers, each allowed to import only itself and the layers below it:

- ``jaxdqn.kernels``: the optional CPU kernels (numba), and the array layouts they share;
- the pure core, the modules at the top of ``jaxdqn``: jax, flax and optax only, no files;
- ``jaxdqn.host``: gymnasium, the loop, runs, checkpoints, metrics, plots;
- ``jaxdqn.cli``: the command line.

Also: the pure core loads no host package, only ``core`` jits, the agent never imports the
replay, no two modules import each other (through any chain, lazy imports included), and no
function is longer than ``MAX_FUNCTION_LINES``.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxdqn"
HOST_PACKAGES = ["gymnasium", "orbax", "matplotlib"]
MAX_FUNCTION_LINES = 80
LAYERS = ["kernels", "pure", "host", "cli"]  # bottom to top


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def layer_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) > 1 and parts[1] in ("kernels", "host", "cli"):
        return parts[1]
    return "pure"


PURE_CORE = sorted(m for m in MODULES if layer_of(m) == "pure" and m != "jaxdqn")


def imported_names(path: Path) -> set[str]:
    """Every module ``path`` imports anywhere in its code (lazy imports too), and for ``from M
    import x`` also ``M.x`` (which may be a module). ``from P import m`` of a module ``m`` of the
    package ``P`` names ``P.m`` alone: a package's modules import their siblings so, and that
    does not make them depend on what the package re-exports."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            named = {f"{node.module}.{alias.name}" for alias in node.names}
            if not named <= set(MODULES):
                found.add(node.module)
            found |= named
    return found


def imports_of(module: str) -> set[str]:
    """The ``jaxdqn`` modules that ``module`` imports."""
    return {name for name in imported_names(MODULES[module]) if name in MODULES and name != module}


def test_the_parser_sees_the_imports():
    assert "jaxdqn.kernels.dispatch" in imports_of("jaxdqn.replay.sum_tree")
    assert "jaxdqn.host.loop" in imports_of("jaxdqn.host.training")
    assert {"kernels", "pure", "host", "cli"} == {layer_of(m) for m in MODULES}


@pytest.mark.parametrize("module", sorted(MODULES))
def test_a_module_imports_only_its_layer_and_the_layers_below(module):
    allowed = LAYERS[: LAYERS.index(layer_of(module)) + 1]
    above = {name for name in imports_of(module) if layer_of(name) not in allowed}
    if module == "jaxdqn":  # the package's lazy train/sweep/resume/train_tabular/load_run (its __getattr__)
        above -= {"jaxdqn.host", "jaxdqn.host.training", "jaxdqn.host.tabular", "jaxdqn.host.runs"}
    assert above == set()


def test_no_import_cycles():
    graph = {module: imports_of(module) - {"jaxdqn"} for module in MODULES}
    state: dict[str, str] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for name in sorted(graph[module]):
            if state.get(name) == "open":
                raise AssertionError(" -> ".join([*path[path.index(name) :], name]))
            if name not in state:
                visit(name, [*path, name])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


BLOCKER = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {blocked!r}:
            raise ImportError(f"blocked host package {{name}}")
sys.meta_path.insert(0, Block())
import importlib
for module in {modules!r}:
    importlib.import_module(module)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in {blocked!r})
print("loaded:", loaded)
"""


def test_pure_core_imports_with_host_packages_blocked():
    code = BLOCKER.format(blocked=HOST_PACKAGES, modules=["jaxdqn", *PURE_CORE])
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "loaded: []" in result.stdout


def test_the_blocker_does_block_a_host_module():
    code = BLOCKER.format(blocked=HOST_PACKAGES, modules=["jaxdqn.host.envs"])
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode != 0 and "blocked host package gymnasium" in result.stderr


@pytest.mark.parametrize("module", PURE_CORE)
def test_pure_core_modules_name_no_host_package(module):
    assert not {name for name in imported_names(MODULES[module]) if name.split(".")[0] in HOST_PACKAGES}


def calls_jit(path: Path) -> list[int]:
    """Lines that call or reference ``jax.jit`` / a bare ``jit`` imported from jax."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr in ("jit", "pmap") and getattr(node.value, "id", "") == "jax":
            lines.append(node.lineno)
        if isinstance(node, ast.ImportFrom) and node.module == "jax" and any(a.name == "jit" for a in node.names):
            lines.append(node.lineno)
    return lines


# the modules that build programs: the deep agents' and the tabular ones
JIT_MODULES = ("jaxdqn.core", "jaxdqn.tabular.programs")


def test_only_the_program_modules_call_jax_jit():
    offenders = {m: calls_jit(p) for m, p in MODULES.items() if m not in JIT_MODULES and calls_jit(p)}
    assert offenders == {}
    assert all(calls_jit(MODULES[m]) for m in JIT_MODULES), "the check must see their own jit calls"


def test_the_agent_package_does_not_import_the_replay():
    agent_modules = [m for m in MODULES if m == "jaxdqn.agent" or m.startswith("jaxdqn.agent.")]
    assert len(agent_modules) > 3
    for module in agent_modules:
        assert not {name for name in imports_of(module) if name.startswith("jaxdqn.replay")}, module
    assert "jaxdqn.agent.learners" in imports_of("jaxdqn.agent.agent")  # the parser does see its imports


def room(module: str) -> str:
    """The part of the package a module belongs to: its subpackage (``jaxdqn.replay``), or the
    module itself at the top (``jaxdqn.core``)."""
    return ".".join(module.split(".")[:2])


def room_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for module in MODULES:
        graph.setdefault(room(module), set())
        graph[room(module)] |= {room(name) for name in imports_of(module)} - {room(module), "jaxdqn"}
    return graph


def floors(graph: dict[str, set[str]]) -> dict[str, int]:
    """Each room's floor: 1 for a room that imports no other, else one above the highest it imports
    (so the number of floors is the longest chain of imports between rooms); a circle raises."""
    found: dict[str, int] = {}

    def floor(name: str, path: tuple[str, ...]) -> int:
        if name in path:
            raise AssertionError("a circle between rooms: " + " -> ".join([*path[path.index(name) :], name]))
        if name not in found:
            found[name] = 1 + max((floor(below, (*path, name)) for below in graph[name]), default=0)
        return found[name]

    for name in graph:
        floor(name, ())
    return found


MAX_FLOORS = 9


def test_the_package_is_a_few_rooms_on_few_floors():
    """The shape of the house: at least three subpackages (areas a fork finds by folder), no circle
    between them, and no chain of imports between its rooms longer than ``MAX_FLOORS``."""
    graph = room_graph()
    assert len({r for r in graph if r != "jaxdqn" and (PACKAGE / r.split(".")[1]).is_dir()}) >= 3
    assert max(floors(graph).values()) <= MAX_FLOORS, floors(graph)


def test_the_floor_count_sees_a_chain_and_a_circle():
    assert floors({"a": {"b"}, "b": {"c"}, "c": set()}) == {"a": 3, "b": 2, "c": 1}
    with pytest.raises(AssertionError, match="a -> b -> a"):
        floors({"a": {"b"}, "b": {"a"}})


def long_functions(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    return [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines, line {node.lineno})"
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]


def test_no_function_is_longer_than_the_limit():
    offenders = {m: long_functions(p) for m, p in MODULES.items() if long_functions(p)}
    assert offenders == {}


def test_the_length_check_sees_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "long.py").write_text(f"def long():\n{body}\n")
    assert long_functions(tmp_path / "long.py") == [f"long ({MAX_FUNCTION_LINES + 1} lines, line 1)"]


def test_the_builder_is_the_one_pure_module_that_knows_both_configs_and_pieces():
    """The pieces take plain arguments: no pure module but the edge (``jaxdqn.builder``) and the
    presets (configs themselves) reads a config class, and the configs know no piece."""
    assert {m for m in PURE_CORE if "jaxdqn.config" in imports_of(m)} == {"jaxdqn.builder", "jaxdqn.presets"}
    assert imports_of("jaxdqn.config") == set()
