"""The worked example of ``docs/adding-a-method.md`` runs as written, and trains what it says: a
learner registered by name, picked by ``AgentConfig.learner``, whose loss is the pseudo-Huber TD
loss with a scale of its own, swept across the members of one process."""

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flat import flat

from jaxdqn import state_paths, targets
from jaxdqn.agent import learners, make_agent, make_optimizer
from jaxdqn.agent.networks import make_network
from jaxdqn.config import AgentConfig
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


def test_the_example_trains_every_member_with_its_own_scale(example):
    result = example["result"]
    assert result.config.agent.learner == "pseudo-huber"
    assert len(result.summary["final_eval_return"]) == 4  # 2 settings x 2 seeds
    assert np.all(np.asarray(result.state.agent.step) > 0)  # it did update
    np.testing.assert_array_equal(result.state.agent.learner_hyper["scale"], [0.5, 0.5, 5.0, 5.0])
    assert "pseudo-huber" in learners.LEARNERS


def test_a_swept_member_trains_as_the_same_setting_alone(example):
    """Member (setting 1, seed i) of the example's sweep computes what a sweep of that setting
    alone computes: the scale reaches the loss through the member's own state leaf."""
    alone = example["jaxdqn"].sweep(example["cfg"], [{"learner.scale": 5.0}], progress=False)
    swept = example["result"].state.agent.params
    np.testing.assert_allclose(flat(swept)[2:], flat(alone.state.agent.params), rtol=1e-6, atol=1e-7)
    assert not np.allclose(flat(swept)[0], flat(swept)[2])  # the other scale trained otherwise


def test_the_registered_learner_minimises_the_pseudo_huber_loss_at_the_members_scale(example):
    network = make_network(2, hidden_sizes=(16,))
    agent = make_agent(network, make_optimizer(), "pseudo-huber")
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    assert {name: float(v) for name, v in state.learner_hyper.items()} == {"scale": 1.0}  # the declared default
    state = state_paths.write(state, {("learner_hyper", "scale"): jnp.float32(2.0)})
    batch = batch_of(jax.random.key(1))
    weights = jnp.linspace(0.5, 1.0, 16)
    _, priority, metrics = agent.update(state, batch, weights)
    q_tm1, q_t = agent.q_values(state.params, batch.obs_tm1), agent.q_values(state.target_params, batch.obs_t)
    td = jax.vmap(targets.q_learning)(q_tm1, batch.a_tm1, batch.r_t, batch.discount_t, q_t)
    np.testing.assert_allclose(priority, jnp.abs(td), rtol=1e-6)
    expected = jnp.mean(weights * 4.0 * (jnp.sqrt(1.0 + (td / 2.0) ** 2) - 1.0))
    assert float(metrics["loss"]) == pytest.approx(float(expected), rel=1e-5)


def test_a_sweep_of_a_value_the_learner_does_not_declare_is_refused_naming_what_it_has(example):
    cfg = dataclasses.replace(example["cfg"], total_steps=100)
    with pytest.raises(ValueError, match=r"agent.learner_hyper has no 'temperature' \(it has scale\)"):
        example["jaxdqn"].sweep(cfg, [{"learner.temperature": 1.0}], progress=False)
    with pytest.raises(ValueError, match=r"learner.scale='big' must be a finite number"):
        example["jaxdqn"].sweep(cfg, [{"learner.scale": "big"}], progress=False)


def test_an_unknown_learner_is_refused_naming_the_registered_ones():
    network = make_network(2, hidden_sizes=(16,))
    with pytest.raises(
        ValueError, match=r"learner='c52' is unknown: choose one of \[.*'q_learning'.*\], or register it"
    ):
        make_agent(network, make_optimizer(), "c52")


def test_a_learner_metric_may_not_take_a_reserved_name():
    network = make_network(2, hidden_sizes=(16,))
    base = make_agent(network, make_optimizer())

    def clashing(params, target_params, batch, key, hyper):
        per_sample, priority, metrics = base.learner.loss(params, target_params, batch, key, hyper)
        return per_sample, priority, {**metrics, "loss": jnp.mean(per_sample)}

    agent = make_agent(network, make_optimizer(), base.learner._replace(loss=clashing))
    with pytest.raises(ValueError, match=r"the learner's metrics \['loss'\] use names reserved"):
        agent.update(agent.init(jax.random.key(0), jnp.zeros(4)), batch_of(jax.random.key(1)), jnp.ones(16))


def test_a_run_of_a_learner_this_process_does_not_know_evaluates(example, tmp_path, monkeypatch):
    from envs_for_tests import counting_config, register

    from jaxdqn.host.evaluation import evaluate_run
    from jaxdqn.host.training import train

    register()
    train(counting_config(agent=AgentConfig(learner="pseudo-huber"), out=str(tmp_path / "run")), progress=False)
    monkeypatch.delitem(learners.LEARNERS, "pseudo-huber")  # as in a fresh `jaxdqn eval` process
    result = evaluate_run(tmp_path / "run", episodes=2)
    assert np.asarray(result["returns"]).shape[0] == 2  # one row per seed
