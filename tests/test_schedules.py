import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdqn.policy import anneal_schedule, beta_schedule


def test_beta_schedule_is_linear_from_beta0_to_one():
    beta = beta_schedule(1000)
    np.testing.assert_allclose(
        [float(beta(t, 0.4)) for t in (0, 250, 500, 1000, 5000)], [0.4, 0.55, 0.7, 1.0, 1.0], rtol=1e-6
    )


def test_linear_epsilon_decays_over_the_fraction_then_stays():
    epsilon = anneal_schedule("linear", 1000)
    got = [float(epsilon(t, 1.0, 0.1, 0.5)) for t in (0, 250, 500, 501, 10_000)]
    np.testing.assert_allclose(got, [1.0, 0.55, 0.1, 0.1, 0.1], rtol=1e-6)


def test_exponential_epsilon_is_geometric():
    epsilon = anneal_schedule("exponential", 100)
    got = [float(epsilon(t, 1.0, 0.01, 1.0)) for t in (0, 50, 100, 200)]
    np.testing.assert_allclose(got, [1.0, 0.1, 0.01, 0.01], rtol=1e-5)


def test_schedules_take_traced_per_member_values():
    epsilon = jax.jit(jax.vmap(anneal_schedule("linear", 100), in_axes=(None, 0, 0, 0)))
    got = epsilon(50, jnp.array([1.0, 0.5]), jnp.array([0.0, 0.1]), jnp.array([1.0, 0.25]))
    np.testing.assert_allclose(np.asarray(got), [0.5, 0.1], rtol=1e-6)


def test_unknown_schedule_is_refused():
    with pytest.raises(ValueError, match="schedule='cosine' is invalid"):
        anneal_schedule("cosine", 10)
