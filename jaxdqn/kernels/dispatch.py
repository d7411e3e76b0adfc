"""Whether the CPU kernels run: the switch, the checks, the fallback and the kernels' disk cache.

The sum tree's and the replay's CPU kernels (``jaxdqn.kernels.sum_tree``,
``jaxdqn.kernels.replay``: numba-compiled XLA FFI handlers, ``jaxdqn.kernels.numba_ffi``) may only ever
be wrong in speed: their jnp definitions are the specification, and wherever a kernel cannot
run, its definition runs instead. ``kernel_or_definition`` is the one place that decides, when
a program is traced:

- ``JAXDQN_CPU_KERNELS=0`` turns every kernel off, and numba is then never imported; ``1`` (the
  default) lets them run. It is read whenever a program is traced, so set it before a run.
- numba and the kernel modules must import, and the XLA FFI C API of the installed jaxlib (the version in the
  ``c_api.h`` it ships, ``jax.ffi.include_dir()``) must be one whose call-frame layout the
  handlers were written for (``KNOWN_FFI_API``).
- A kernel whose compilation or registration fails raises ``KernelUnavailable`` while its
  program is traced, and that program runs the definition.

Each reason warns once per process (a ``RuntimeWarning`` that names it). At run time a handler
checks the call frame it is given (sizes, argument and result counts, dtypes, ranks) and fails
the call with an XLA error instead of reading a layout it does not know.

numba caches a compiled handler on disk keyed on its own source file only, but the handlers
inline helpers and constants of other modules; so the cache lives in a folder named by a hash of
every module the kernels are compiled from (``kernel_sources``) and numba's version, and an
edit anywhere in them compiles afresh instead of serving stale code.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib
import importlib.metadata
import os
import re
import shutil
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

import jax

SWITCH = "JAXDQN_CPU_KERNELS"
KERNEL_MODULES = ("kernels.sum_tree", "kernels.replay")  # the modules whose handlers run as kernels (in jaxdqn)
# XLA FFI C API versions (major, minor) whose call frame, buffers, attributes, metadata query and
# XLA_FFI_Error_Create the handlers read as jaxdqn.kernels.numba_ffi lays them out (checked against the
# c_api.h of jaxlib 0.8.1-0.10.2). 0.1 (jaxlib 0.7) has the same structs, but its metadata query
# carries no api for the handler to read the version from, so registration fails there. A later
# minor version is added here once checked against its c_api.h.
KNOWN_FFI_API = ((0, 2), (0, 3))
PACKAGE = Path(__file__).parents[1]  # the jaxdqn folder

_lock = threading.Lock()  # registration and warnings (compile_ahead traces in a background thread)
_warned: set[str] = set()


class KernelUnavailable(RuntimeError):
    """A CPU kernel could not be compiled or registered; its program runs the jnp definition."""


def warn_once(reason: str) -> None:
    """Warn that the CPU kernels (or one of them) do not run, once per ``reason``."""
    with _lock:
        if reason in _warned:
            return
        _warned.add(reason)
    message = f"jaxdqn's CPU kernels: {reason}; the jnp definitions run instead (same results, slower)."
    warnings.warn(message, RuntimeWarning, stacklevel=3)


def switched_on() -> bool:
    """``JAXDQN_CPU_KERNELS``: unset or ``1`` -> on, ``0`` -> off; anything else is refused."""
    value = os.environ.get(SWITCH, "1").strip()
    if value not in ("0", "1"):
        raise ValueError(f"{SWITCH}={value!r} is invalid: set it to 1 (CPU kernels on, the default) or 0 (off).")
    return value == "1"


def ffi_api_version(include_dir: str | None = None) -> tuple[int, int] | None:
    """``(major, minor)`` of the XLA FFI C API in jaxlib's ``xla/ffi/api/c_api.h``, or ``None``
    when the header is missing or names none."""
    try:
        header = Path(include_dir or jax.ffi.include_dir()) / "xla" / "ffi" / "api" / "c_api.h"
        text = header.read_text()
    except (OSError, AttributeError):
        return None
    found = [re.search(rf"#define XLA_FFI_API_{part}\s+(\d+)", text) for part in ("MAJOR", "MINOR")]
    if found[0] is None or found[1] is None:
        return None
    return int(found[0].group(1)), int(found[1].group(1))


@functools.cache
def _why_not_loadable() -> str | None:
    """Why the kernels cannot load in this process (the FFI API, numba), or ``None``."""
    version = ffi_api_version()
    if version not in KNOWN_FFI_API:
        known = ", ".join(f"{major}.{minor}" for major, minor in KNOWN_FFI_API)
        jaxlib = importlib.metadata.version("jaxlib")
        return f"jaxlib {jaxlib} has XLA FFI API {version}, not one the handlers were written for ({known})"
    try:  # the kernel modules import numba and build their handlers' checks (nothing compiles yet)
        for module in KERNEL_MODULES:
            importlib.import_module(f"jaxdqn.{module}")
    except Exception as error:  # no numba, a numba that fails on this numpy, or one whose API moved
        return f"numba or the kernel modules cannot be imported ({type(error).__name__}: {error})"
    return None


def enabled() -> bool:
    """Whether programs traced now use the CPU kernels (warns once where they cannot)."""
    if not switched_on():
        return False
    reason = _why_not_loadable()
    if reason is not None:
        warn_once(reason)
        return False
    return True


def kernel_or_definition(kernel: Callable, definition: Callable, *operands, use_kernel: bool = True):
    """``kernel(*operands)`` when the program runs on CPU, the kernels are ``enabled`` and the
    caller offers the kernel for this case (``use_kernel``: e.g. a replay built with
    ``kernels=False``, or a case the kernel does not cover), else ``definition(*operands)`` (the
    jnp program, which every other platform runs; ``jax.lax.platform_dependent`` picks at
    lowering time). A kernel that raises ``KernelUnavailable`` while traced is replaced by its
    definition there too. The one place the core decides between a kernel and its definition."""
    if not (use_kernel and enabled()):
        return definition(*operands)

    def on_cpu(*values):
        try:
            return kernel(*values)
        except KernelUnavailable:
            return definition(*values)

    return jax.lax.platform_dependent(*operands, cpu=on_cpu, default=definition)


def kernel_sources(package: Path = PACKAGE) -> list[Path]:
    """The kernel modules and every ``jaxdqn`` module they import, transitively: the code and
    constants numba compiles into the handlers."""

    def path_of(name: str) -> Path:  # "kernels.replay" -> package/kernels/replay.py
        return package.joinpath(*name.split(".")).with_suffix(".py")

    seen: set[str] = set()
    pending = ["kernels.numba_ffi", *KERNEL_MODULES]
    while pending:
        name = pending.pop()
        if name in seen or not path_of(name).exists():
            continue
        seen.add(name)
        for node in ast.walk(ast.parse(path_of(name).read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "jaxdqn":
                module = node.module.partition(".")[2]
                pending += [f"{module}.{alias.name}".lstrip(".") for alias in node.names] + [module]
            elif isinstance(node, ast.Import):
                pending += [alias.name.partition(".")[2] for alias in node.names if alias.name.startswith("jaxdqn.")]
    return sorted(path_of(name) for name in seen)


def cache_key(sources: list[Path], numba_version: str) -> str:
    """A hash of ``sources``' names (with their folder) and bytes and of numba's version."""
    digest = hashlib.sha256(numba_version.encode())
    for path in sources:
        digest.update("/".join(path.parts[-2:]).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@functools.cache
def cache_dir() -> Path | None:
    """The folder numba caches the handlers in: ``jaxdqn/__pycache__/kernels-numbaV-KEY`` (the
    folders of older sources for the same numba are removed), else
    ``$XDG_CACHE_HOME/jaxdqn/kernels-numbaV-KEY``, else ``None`` (no disk cache: they compile in
    every process)."""
    import numba

    prefix = f"kernels-numba{numba.__version__}-"  # another numba (another venv) keeps its own
    name = prefix + cache_key(kernel_sources(), numba.__version__)
    in_tree = PACKAGE / "__pycache__"
    user = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "jaxdqn"
    for base in (in_tree, user):
        try:
            (base / name).mkdir(parents=True, exist_ok=True)
            probe = base / name / f".probe-{os.getpid()}"
            probe.touch()
            probe.unlink()
        except OSError:
            continue
        if base == in_tree:
            for old in base.glob(prefix + "*"):
                if old.name != name:
                    shutil.rmtree(old, ignore_errors=True)
        return base / name
    return None
