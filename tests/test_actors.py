"""Actors (``jaxdqn.actors``): the numpy and jnp forms take the same actions, a block's plan
takes the actions one step at a time would, and epsilon-greedy is ``policy.epsilon_greedy``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdqn import policy
from jaxdqn.actors import act, epsilon_greedy, make_actor
from jaxdqn.config import ExplorationConfig

ACTOR = epsilon_greedy(policy.anneal_schedule("linear", 100))


def block(seed, members=3, steps=6, envs=4, width=2):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(size=(members, steps, envs, width)).astype(np.float32)
    values = rng.uniform(size=(members, steps)).astype(np.float32)
    return noise, values


@pytest.mark.parametrize("seed", range(5))
def test_numpy_and_jnp_forms_take_the_same_actions(seed):
    noise, epsilon = block(seed)
    q = np.random.default_rng(seed + 10).normal(size=(3, 4, 5)).astype(np.float32)
    for k in range(noise.shape[1]):
        on_host = act(ACTOR, q, noise[:, k], epsilon[:, k], xp=np)
        traced = jax.jit(lambda q, n, e: act(ACTOR, q, n, e))(q, noise[:, k], epsilon[:, k])
        assert on_host.dtype == np.int32
        np.testing.assert_array_equal(on_host, np.asarray(traced))


def test_a_block_plan_takes_the_actions_of_epsilon_greedy_step_by_step():
    noise, epsilon = block(2, width=ACTOR.noise_width)
    epsilon[:, [1, 4]] = 1.0  # every env explores at steps 1 and 4
    q = np.random.default_rng(3).normal(size=(3, 4, 5)).astype(np.float32)
    plan = ACTOR.prepare(noise, epsilon, 5, np)
    needs_q = ACTOR.needs_q(plan)
    np.testing.assert_array_equal(needs_q, ~(noise[..., 0] < epsilon[..., None]).all(axis=(0, 2)))
    assert not needs_q[[1, 4]].any() and needs_q.any()
    for k in range(6):
        chosen = policy.epsilon_greedy(q, epsilon[:, k, None], noise[:, k, :, 0], noise[:, k, :, 1], xp=np)
        np.testing.assert_array_equal(ACTOR.choose(plan, k, q, np), chosen)
        if not needs_q[k]:  # no Q-values: they would not decide these steps
            np.testing.assert_array_equal(ACTOR.choose(plan, k, None, np), chosen)
    assert plan.random_actions.dtype == np.int32 and plan.random_actions.max() < 5


def test_epsilon_greedy_at_the_extremes():
    noise, _ = block(4)
    q = np.random.default_rng(5).normal(size=(3, 4, 5)).astype(np.float32)
    greedy = act(ACTOR, q, noise[:, 0], np.zeros(3, np.float32), xp=np)
    np.testing.assert_array_equal(greedy, q.argmax(-1))
    explore = act(ACTOR, q, noise[:, 0], np.ones(3, np.float32), xp=np)
    np.testing.assert_array_equal(explore, np.floor(noise[:, 0, :, 1] * 5).astype(np.int32))


def test_the_schedule_reads_the_member_hyperparameters():
    hyper = {"start_e": 1.0, "end_e": 0.1, "exploration_fraction": 0.5}
    values = ACTOR.schedule(jnp.arange(0, 100, 25), hyper)  # decay over 50 steps
    np.testing.assert_allclose(np.asarray(values), [1.0, 0.55, 0.1, 0.1], rtol=1e-6)
    assert values.dtype == jnp.float32


def test_an_unknown_policy_is_refused_naming_the_registered_ones():
    with pytest.raises(
        ValueError, match=r"policy='softmax' is unknown: choose one of \['boltzmann', 'epsilon-greedy', 'value-noise'\]"
    ):
        make_actor("softmax", 100, 2)
    with pytest.raises(ValueError, match="policy='' is invalid: name an actor"):
        ExplorationConfig(policy="")


def test_make_actor_builds_epsilon_greedy_from_the_config():
    actor = make_actor("epsilon-greedy", 100, 2, schedule="exponential", end_e=0.01)
    assert actor.value_name == "epsilon" and actor.noise_width == 2
    hyper = dict(actor.hyperparameters)
    assert hyper == {"start_e": 1.0, "end_e": 0.01, "exploration_fraction": 0.5}  # unset start_e: 1.0
    np.testing.assert_allclose(np.asarray(actor.schedule(jnp.array([0, 25, 50]), hyper)), [1.0, 0.1, 0.01], rtol=1e-5)
