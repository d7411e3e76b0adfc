"""The worked example of ``docs/adding-a-method.md`` runs as written, and trains what it says: a
learner registered by name, picked by ``AgentConfig.learner``, whose loss is the L1 TD loss."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdqn import learners, targets
from jaxdqn.agent import make_agent, make_optimizer
from jaxdqn.config import AgentConfig, NetworkConfig, OptimizerConfig
from jaxdqn.networks import make_network
from jaxdqn.types import Batch

DOC = Path(__file__).resolve().parents[1] / "docs" / "adding-a-method.md"


@pytest.fixture(scope="module")
def example():
    """The doc's code, run once; the learner it registers is taken out again afterwards."""
    (code,) = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    saved = dict(learners.LEARNERS)
    scope: dict = {}
    try:
        exec(code, scope)
        yield scope
    finally:
        learners.LEARNERS.clear()
        learners.LEARNERS.update(saved)


def batch_of(key, size=16):
    k1, k2, k3 = jax.random.split(key, 3)
    return Batch(
        obs_tm1=jax.random.normal(k1, (size, 4)),
        a_tm1=jax.random.randint(k2, (size,), 0, 2),
        r_t=jax.random.normal(k3, (size,)),
        discount_t=jnp.full((size,), 0.99),
        obs_t=jax.random.normal(k1, (size, 4)) + 1.0,
        index=jnp.zeros((size,), jnp.int32),
        weight=jnp.ones((size,), jnp.float32),
    )


def test_the_example_trains_every_seed_with_its_learner(example):
    result = example["result"]
    assert result.config.agent.learner == "l1"
    assert len(result.summary["final_eval_return"]) == 2
    assert np.all(np.asarray(result.state.agent.step) > 0)  # it did update
    assert "l1" in learners.LEARNERS


def test_the_registered_learner_minimises_the_l1_td_loss(example):
    network = make_network(NetworkConfig(hidden_sizes=(16,)), 2)
    agent = make_agent(AgentConfig(learner="l1"), network, make_optimizer(OptimizerConfig()))
    default = make_agent(AgentConfig(), network, make_optimizer(OptimizerConfig()))
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    batch = batch_of(jax.random.key(1))
    weights = jnp.linspace(0.5, 1.0, 16)
    _, priority, metrics = agent.update(state, batch, weights)
    q_tm1, q_t = agent.q_values(state.params, batch.obs_tm1), agent.q_values(state.target_params, batch.obs_t)
    td = jax.vmap(targets.q_learning)(q_tm1, batch.a_tm1, batch.r_t, batch.discount_t, q_t)
    np.testing.assert_allclose(priority, jnp.abs(td), rtol=1e-6)
    assert float(metrics["loss"]) == pytest.approx(float(jnp.mean(weights * jnp.abs(td))), rel=1e-6)
    _, _, l2_metrics = default.update(state, batch, weights)  # the L2 default learns another loss
    assert float(l2_metrics["loss"]) == pytest.approx(float(jnp.mean(weights * 0.5 * td**2)), rel=1e-6)


def test_an_unknown_learner_is_refused_naming_the_registered_ones():
    network = make_network(NetworkConfig(hidden_sizes=(16,)), 2)
    with pytest.raises(
        ValueError, match=r"learner='c52' is unknown: choose one of \[.*'q_learning'.*\], or register it"
    ):
        make_agent(AgentConfig(learner="c52"), network, make_optimizer(OptimizerConfig()))


def test_a_learner_metric_may_not_take_a_reserved_name():
    network = make_network(NetworkConfig(hidden_sizes=(16,)), 2)
    base = make_agent(AgentConfig(), network, make_optimizer(OptimizerConfig()))

    def clashing(params, target_params, batch, key, hyper):
        per_sample, priority, metrics = base.learner.loss(params, target_params, batch, key, hyper)
        return per_sample, priority, {**metrics, "loss": jnp.mean(per_sample)}

    agent = make_agent(AgentConfig(), network, make_optimizer(OptimizerConfig()), learner=learners.Learner(clashing))
    with pytest.raises(ValueError, match=r"the learner's metrics \['loss'\] use names reserved"):
        agent.update(agent.init(jax.random.key(0), jnp.zeros(4)), batch_of(jax.random.key(1)), jnp.ones(16))


def test_a_run_of_a_learner_this_process_does_not_know_evaluates(example, tmp_path, monkeypatch):
    from envs_for_tests import counting_config, register

    from jaxdqn.host.evaluation import evaluate_run
    from jaxdqn.host.training import train

    register()
    train(counting_config(agent=AgentConfig(learner="l1"), out=str(tmp_path / "run")), progress=False)
    monkeypatch.delitem(learners.LEARNERS, "l1")  # as in a fresh `jaxdqn eval` process
    result = evaluate_run(tmp_path / "run", episodes=2)
    assert np.asarray(result["returns"]).shape[0] == 2  # one row per seed
