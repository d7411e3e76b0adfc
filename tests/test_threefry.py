"""The unrolled CPU lowering of threefry: the same bits as JAX's rolled loop, without the loop."""

import jax
import numpy as np
import pytest

import jaxdqn.core  # noqa: F401  (registers the lowering on import)
from jaxdqn.kernels import threefry


def compiled_text(fn, *args) -> str:
    return jax.jit(fn).lower(*args).compile().as_text()


def test_draws_are_bit_for_bit_the_rolled_loops_and_lower_without_a_while(monkeypatch):
    key = jax.random.key(7)

    def unrolled(k):
        return jax.random.bits(k, (4, 1000))

    def rolled(k):  # another program, so not a lowering cached from the first
        return jax.random.bits(k, (4, 1000)) + np.uint32(0)

    assert " while(" not in compiled_text(unrolled, key)
    monkeypatch.setenv("JAXDQN_CPU_KERNELS", "0")
    assert " while(" in compiled_text(rolled, key)
    np.testing.assert_array_equal(jax.jit(rolled)(key), np.asarray(jax.jit(unrolled)(key)))
    monkeypatch.delenv("JAXDQN_CPU_KERNELS")
    keys = jax.random.split(jax.random.key(1), 3)
    for shape in [(3,), (32, 4), (5, 7, 2)]:  # randint and uniform too, through vmap

        def draws(k, shape=shape):
            return jax.random.randint(k, shape, 0, 977), jax.random.uniform(k, shape)

        got = jax.jit(jax.vmap(draws))(keys)
        monkeypatch.setenv("JAXDQN_CPU_KERNELS", "0")
        want = jax.jit(jax.vmap(lambda k, draws=draws: jax.tree.map(lambda x: x + 0, draws(k))))(keys)
        monkeypatch.delenv("JAXDQN_CPU_KERNELS")
        jax.tree.map(np.testing.assert_array_equal, got, want)


def test_a_jax_without_the_expected_internals_keeps_its_own_lowering(monkeypatch):
    monkeypatch.setattr(threefry, "lowering_rules", lambda: None)
    with pytest.warns(RuntimeWarning, match="rolled CPU loop stays"):
        assert threefry.unroll_on_cpu.__wrapped__() is False
    assert threefry.unroll_on_cpu() is True  # registered once, on import
