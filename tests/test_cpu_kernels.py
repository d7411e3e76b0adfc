"""The CPU kernels may only be wrong in speed: the switch, the fallback, the handlers' own checks
of the call frame, thread-safe registration and a disk cache that cannot serve stale code."""

import json
import os
import shutil
import subprocess
import sys
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdqn.kernels import dispatch, numba_ffi
from jaxdqn.kernels import sum_tree as sum_tree_kernels
from jaxdqn.replay import sum_tree


@pytest.fixture
def fresh_checks(monkeypatch):
    """Forget the process's verdict and warnings, and restore them after the test."""
    dispatch._why_not_loadable.cache_clear()
    monkeypatch.setattr(dispatch, "_warned", set())
    yield
    dispatch._why_not_loadable.cache_clear()


def tree_and_update():
    rng = np.random.default_rng(0)
    tree = sum_tree.init(5000)
    indices = jnp.asarray(rng.integers(0, 5000, 300), jnp.int32)  # with duplicates
    return tree, indices, jnp.asarray(rng.uniform(0.1, 2.0, 300), jnp.float32)


def lowered_text(fn, *args) -> str:
    return jax.jit(fn).lower(*args).as_text()


def test_on_by_default_a_program_calls_the_kernel():
    tree, indices, values = tree_and_update()
    assert dispatch.enabled()
    assert "jaxdqn_sum_tree_set" in lowered_text(lambda n, i, v: sum_tree.set(tree.replace(nodes=n), i, v).nodes,
                                                 tree.nodes, indices, values)  # fmt: skip


def test_switched_off_programs_are_the_jnp_definitions(monkeypatch, fresh_checks):
    monkeypatch.setenv("JAXDQN_CPU_KERNELS", "0")
    tree, indices, values = tree_and_update()

    def update(nodes, i, v):
        return sum_tree.set(tree.replace(nodes=nodes), i, v).nodes

    assert "custom_call" not in lowered_text(update, tree.nodes, indices, values)
    np.testing.assert_array_equal(
        jax.jit(update)(tree.nodes, indices, values), sum_tree.set_jnp(tree, indices, values).nodes
    )
    filled = sum_tree.set_jnp(tree, indices, values)
    targets = jnp.linspace(0.0, float(sum_tree.total(filled)) * 0.999, 64)
    np.testing.assert_array_equal(sum_tree.find(filled, targets), sum_tree.find_jnp(filled, targets))


def test_switched_off_the_replay_programs_call_no_kernel(monkeypatch, fresh_checks):
    from jaxdqn.replay import make_replay

    monkeypatch.setenv("JAXDQN_CPU_KERNELS", "0")
    replay = make_replay(capacity=64, num_envs=2, n_step=3, prioritized=True)
    buffer = replay.init(jnp.zeros(4))

    def sample_and_update(buffer, key):
        buffer = replay.sync(buffer, whole=False)
        batch = replay.sample(buffer, key, 16, 0.4)
        return replay.update_priorities(buffer, batch.index, batch.r_t)

    assert "custom_call" not in lowered_text(sample_and_update, buffer, jax.random.key(0))


def test_the_switch_refuses_other_values(monkeypatch):
    monkeypatch.setenv("JAXDQN_CPU_KERNELS", "off")
    with pytest.raises(ValueError, match=r"JAXDQN_CPU_KERNELS='off' is invalid: set it to 1 .* or 0 \(off\)"):
        dispatch.enabled()


def test_switched_off_a_run_trains_without_importing_numba(tmp_path):
    script = f"""
import dataclasses, json, sys
import jaxdqn
cfg = jaxdqn.get_preset("cartpole-per")
cfg = dataclasses.replace(cfg, num_seeds=2, total_steps=1500, out={str(tmp_path)!r},
    loop=dataclasses.replace(cfg.loop, learning_starts=500, log_every=500, eval_every=0, eval_episodes=1))
result = jaxdqn.train(cfg, progress=False)
print(json.dumps({{"numba": "numba" in sys.modules, "steps": int(result.state.agent.step[0]),
                   "final": result.summary["final_eval_return"]}}))
"""
    env = {**os.environ, "JAXDQN_CPU_KERNELS": "0"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["numba"] is False and report["steps"] == 250  # (1500 - 500) / train_freq 8 * 2 gradient steps
    assert len(report["final"]) == 2


def test_an_ffi_api_it_was_not_written_for_falls_back_with_one_warning(monkeypatch, fresh_checks):
    monkeypatch.setattr(dispatch, "ffi_api_version", lambda include_dir=None: (0, 99))
    tree, indices, values = tree_and_update()
    with pytest.warns(RuntimeWarning, match=r"XLA FFI API \(0, 99\), not one the handlers were written for"):
        assert not dispatch.enabled()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once is enough
        nodes = sum_tree.set(tree, indices, values).nodes
    np.testing.assert_array_equal(nodes, sum_tree.set_jnp(tree, indices, values).nodes)


def test_the_ffi_api_version_is_read_from_jaxlibs_header(tmp_path):
    found = dispatch.ffi_api_version()
    assert found is not None and found in dispatch.KNOWN_FFI_API
    header = tmp_path / "xla" / "ffi" / "api" / "c_api.h"
    header.parent.mkdir(parents=True)
    header.write_text("#define XLA_FFI_API_MAJOR 1\n#define XLA_FFI_API_MINOR 7\n")
    assert dispatch.ffi_api_version(str(tmp_path)) == (1, 7)
    header.write_text("nothing here")
    assert dispatch.ffi_api_version(str(tmp_path)) is None


def test_numba_that_cannot_import_falls_back(monkeypatch, fresh_checks):
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba now raises ImportError
    for module in ("jaxdqn.kernels.numba_ffi", "jaxdqn.kernels.sum_tree", "jaxdqn.kernels.replay"):
        monkeypatch.delitem(sys.modules, module, raising=False)  # imported afresh (restored after)
    with pytest.warns(RuntimeWarning, match=r"numba or the kernel modules cannot be imported \(ModuleNotFoundError"):
        assert not dispatch.enabled()


def test_a_kernel_that_cannot_register_falls_back_to_its_definition(monkeypatch, fresh_checks):
    def refuse(*args, **kwargs):
        raise RuntimeError("handler's API version is incompatible")

    monkeypatch.setattr(jax.ffi, "register_ffi_target", refuse)
    target = numba_ffi.Target("jaxdqn_test_unregistrable", sum_tree_kernels.find_handler)
    warns = pytest.warns(RuntimeWarning, match=r"jaxdqn_test_unregistrable could not be compiled or registered")
    with warns, pytest.raises(dispatch.KernelUnavailable):
        target.name  # noqa: B018 - reading it registers

    def kernel(x):
        return jax.ffi.ffi_call(target.name, jax.ShapeDtypeStruct(x.shape, x.dtype))(x)

    out = dispatch.kernel_or_definition(kernel, lambda x: x + 1.0, jnp.ones(3))
    np.testing.assert_array_equal(out, 2.0 * np.ones(3))


def test_concurrent_first_uses_register_a_target_once(monkeypatch):
    compiled = []
    real = numba_ffi.cfunc

    def counting(*args, **kwargs):
        compiled.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(numba_ffi, "cfunc", counting)
    target = numba_ffi.Target("jaxdqn_test_threads", sum_tree_kernels.find_handler)
    names, errors = [], []

    def read():
        try:
            names.append(target.name)
        except Exception as error:
            errors.append(error)

    threads = [threading.Thread(target=read) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors and names == ["jaxdqn_test_threads"] * 8 and len(compiled) == 1


def find_call(nodes, targets, layout, result_dtype=jnp.int32):
    shapes = (jax.ShapeDtypeStruct(targets.shape, result_dtype), jax.ShapeDtypeStruct(targets.shape, jnp.float32))
    return jax.ffi.ffi_call(sum_tree_kernels.FIND.name, shapes)(nodes, targets, layout=layout)


@pytest.mark.parametrize(
    ("call", "problem"),
    [
        (lambda n, t, lay: find_call(n, t.astype(jnp.int32), lay), "an argument's dtype or rank is not"),
        (lambda n, t, lay: find_call(n, t[0], lay), "an argument's dtype or rank is not"),
        (lambda n, t, lay: find_call(n, t, lay, result_dtype=jnp.float32), "a result's dtype or rank is not"),
        (lambda n, t, lay: find_call(n, t, lay.astype(np.int32)), "the call must have one attribute, an int64 array"),
        (
            lambda n, t, lay: jax.ffi.ffi_call(sum_tree_kernels.FIND.name, jax.ShapeDtypeStruct(t.shape, jnp.int32))(
                n, t, layout=lay
            ),
            "the call must have 2 buffer results",
        ),
        (
            lambda n, t, lay: jax.ffi.ffi_call(
                sum_tree_kernels.FIND.name,
                (jax.ShapeDtypeStruct(t.shape, jnp.int32), jax.ShapeDtypeStruct(t.shape, jnp.float32)),
            )(n, layout=lay),
            "the call must have 2 buffer arguments",
        ),
    ],
)
def test_a_handler_refuses_a_call_it_cannot_read_with_an_xla_error(call, problem):
    tree = sum_tree.set(sum_tree.init(100), jnp.arange(100), jnp.ones(100))
    targets = jnp.linspace(0.0, 99.0, 8)
    layout = sum_tree_kernels.tree_layout(tree.nodes, targets, 100, sum_tree.BRANCHING)
    with pytest.raises(
        jax.errors.JaxRuntimeError, match=rf"INVALID_ARGUMENT: jaxdqn CPU kernel jaxdqn_sum_tree_find: {problem}"
    ):
        jax.block_until_ready(jax.jit(lambda n, t: call(n, t, layout))(tree.nodes, targets))


def test_the_kernel_cache_is_keyed_on_every_module_the_kernels_compile_from(tmp_path):
    sources = {str(path.relative_to(dispatch.PACKAGE)) for path in dispatch.kernel_sources()}
    # the kernels, the frame readers, and the modules whose helpers and constants they inline;
    # they read nothing of the pure core but the shared layouts
    assert {"kernels/sum_tree.py", "kernels/replay.py", "kernels/numba_ffi.py", "kernels/layout.py"} <= sources
    assert all(source.startswith("kernels/") for source in sources)
    copy = tmp_path / "jaxdqn"
    shutil.copytree(dispatch.PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    before = dispatch.cache_key(dispatch.kernel_sources(copy), "0.60.0")
    assert before == dispatch.cache_key(dispatch.kernel_sources(copy), "0.60.0")
    assert before != dispatch.cache_key(dispatch.kernel_sources(copy), "0.61.0")
    helper = copy / "kernels" / "sum_tree.py"  # kernels.replay inlines its set_in_tree
    helper.write_text(helper.read_text().replace("def set_in_tree(", "def set_in_tree(  "))
    assert dispatch.cache_key(dispatch.kernel_sources(copy), "0.60.0") != before
    assert dispatch.cache_dir().name.startswith("kernels-")


STALE_PROBE = """
import jax.numpy as jnp
from jaxdqn.replay import make_replay
replay = make_replay(capacity=8, num_envs=1, prioritized=True)
buffer = replay.init(jnp.zeros(2))
for t in range(4):
    buffer = replay.add(buffer, obs=jnp.zeros((1, 2)), action=jnp.zeros(1, jnp.int32), reward=jnp.zeros(1),
                        terminated=jnp.zeros(1, bool), truncated=jnp.zeros(1, bool), reset=jnp.zeros(1, bool))
buffer = replay.update_priorities(replay.sync(buffer, whole=True), jnp.arange(2), jnp.array([1.0, 3.0]))
print(float(buffer.priority_nodes[:3].sum()))
"""


@pytest.mark.slow
def test_editing_an_inlined_helper_compiles_the_kernels_that_inline_it_afresh(tmp_path):
    """kernels.replay's refresh handler inlines kernels.sum_tree.set_in_tree: numba's own cache,
    keyed on the handler's file, would keep serving the old code after an edit of the helper."""
    shutil.copytree(dispatch.PACKAGE, tmp_path / "jaxdqn", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path / "cache")}

    def probe() -> float:
        run = {"env": env, "cwd": tmp_path, "capture_output": True, "text": True, "timeout": 600}
        done = subprocess.run([sys.executable, "-c", STALE_PROBE], **run)  # cwd: import the copy
        assert done.returncode == 0, done.stderr[-3000:]
        return float(done.stdout.split()[-1])

    before = probe()  # compiles and caches
    assert probe() == before  # from the cache
    helper = tmp_path / "jaxdqn" / "kernels" / "sum_tree.py"
    code = helper.read_text()
    edited = code.replace(
        "            out[base + index] = values[entry]\n", "            out[base + index] = 2 * values[entry]\n"
    )
    assert edited != code
    helper.write_text(edited)
    assert probe() != before
