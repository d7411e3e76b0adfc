import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdqn import targets


def test_three_step_worked_example():
    # r = 1, 0, 0, gamma = 0.99, bootstrap value 100 -> 1 + 0.99**3 * 100 = 98.0299
    value = targets.n_step_target(jnp.array([1.0, 0.0, 0.0]), jnp.full((3,), 0.99), jnp.array(100.0))
    assert float(value) == pytest.approx(98.0299, abs=1e-3)
    assert round(float(value), 2) == 98.03


def test_double_q_worked_example():
    # Online net selects `left` (7 > 4); the target net values `left` at 4.8.
    q_t_selector = jnp.array([7.0, 4.0])
    q_t_value = jnp.array([4.8, 9.0])
    q_tm1 = jnp.array([2.0, 0.0])
    td = targets.double_q_learning(q_tm1, 0, jnp.array(1.0), jnp.array(0.9), q_t_value, q_t_selector)
    assert float(td) == pytest.approx(1.0 + 0.9 * 4.8 - 2.0, rel=1e-6)
    # Plain Q-learning would have bootstrapped from max(q_t_value) = 9.
    td_q = targets.q_learning(q_tm1, 0, jnp.array(1.0), jnp.array(0.9), q_t_value)
    assert float(td_q) == pytest.approx(1.0 + 0.9 * 9.0 - 2.0, rel=1e-6)


def test_double_equals_q_learning_when_selector_is_evaluator():
    rng = np.random.default_rng(0)
    q_tm1, q_t = rng.normal(size=(2, 64, 5)).astype(np.float32)
    a = rng.integers(0, 5, 64)
    r, d = rng.normal(size=64).astype(np.float32), rng.uniform(size=64).astype(np.float32)
    double = jax.vmap(targets.double_q_learning)(q_tm1, a, r, d, q_t, q_t)
    single = jax.vmap(targets.q_learning)(q_tm1, a, r, d, q_t)
    np.testing.assert_array_equal(double, single)


def test_n_step_with_one_step_is_one_step_target():
    r, d, v = jnp.array([0.7]), jnp.array([0.9]), jnp.array(3.0)
    assert float(targets.n_step_target(r, d, v)) == pytest.approx(0.7 + 0.9 * 3.0)


def test_n_step_return_stops_at_zero_discount():
    # A termination (discount 0) at the second step: later rewards are already masked by the
    # caller, and the bootstrap discount is 0.
    ret, disc = targets.n_step_return(jnp.array([1.0, 2.0, 0.0]), jnp.array([0.5, 0.0, 1.0]))
    assert float(ret) == pytest.approx(1.0 + 0.5 * 2.0)
    assert float(disc) == 0.0


def test_losses():
    x = jnp.array([-3.0, -0.5, 0.0, 0.5, 3.0])
    np.testing.assert_allclose(targets.l2_loss(x), 0.5 * x**2)
    np.testing.assert_allclose(targets.huber_loss(x, 1.0), [2.5, 0.125, 0.0, 0.125, 2.5])
    np.testing.assert_allclose(targets.huber_loss(x, 2.0), [4.0, 0.125, 0.0, 0.125, 4.0])
    # The gradient of the Huber loss is the clipped TD error.
    np.testing.assert_allclose(jax.vmap(jax.grad(targets.huber_loss))(x), [-1, -0.5, 0, 0.5, 1])
