"""The edge (``jaxdqn.builder``): a config section reaches a keyword builder as the fields its
signature names, so the pieces built from a ``TrainConfig`` are the ones built by hand with the
same values, and a fork's registered builder gets the config fields it asks for."""

import jax
import numpy as np
import pytest
from envs_for_tests import counting_config

from jaxdqn.actors import ACTORS, epsilon_greedy_of, make_actor
from jaxdqn.agent import make_agent, make_network, make_optimizer
from jaxdqn.agent.learners import LEARNERS, q_learning
from jaxdqn.builder import actor_from, agent_from, fields_of, network_from, settings_for
from jaxdqn.config import AgentConfig, ExplorationConfig, NetworkConfig, OptimizerConfig


def test_a_builder_gets_the_fields_its_signature_names():
    agent = AgentConfig(double=True, loss="huber", huber_delta=2.0, tau=0.5)
    assert settings_for(q_learning, agent) == {"double": True, "loss": "huber", "huber_delta": 2.0}
    explore = ExplorationConfig(start_e=0.7, end_e=0.1, count_beta=0.3)
    assert settings_for(epsilon_greedy_of, explore, exclude=("policy",)) == {
        "schedule": "linear",
        "start_e": 0.7,
        "end_e": 0.1,
        "exploration_fraction": 0.5,
    }


def test_a_builder_that_takes_any_settings_gets_every_field_but_the_excluded():
    def anything(q_values, **settings):
        return settings

    assert settings_for(anything, AgentConfig(), exclude=("learner",)).keys() == fields_of(AgentConfig()).keys() - {
        "learner"
    }


def test_the_pieces_of_a_config_are_the_pieces_built_by_hand():
    cfg = counting_config(
        network=NetworkConfig(hidden_sizes=(8,), dueling=True),
        agent=AgentConfig(double=True, loss="huber", huber_delta=3.0, tau=0.25, target_update_period=7),
        optim=OptimizerConfig(name="rmsprop", learning_rate=1e-3, max_grad_norm=5.0),
    )
    network = network_from(cfg, 2, (1,))
    assert network == make_network(2, obs_shape=(1,), hidden_sizes=(8,), dueling=True)
    built = agent_from(cfg, network)
    by_hand = make_agent(
        network,
        make_optimizer(name="rmsprop", learning_rate=1e-3, max_grad_norm=5.0),
        double=True,
        loss="huber",
        huber_delta=3.0,
        tau=0.25,
        target_update_period=7,
    )
    a, b = (agent.init(jax.random.key(0), np.zeros(1, np.float32)) for agent in (built, by_hand))
    for x, y in zip(jax.tree.leaves(a.params.unpack()), jax.tree.leaves(b.params.unpack()), strict=True):
        np.testing.assert_array_equal(x, y)
    assert {k: float(v) for k, v in a.hyper.items()} == {"tau": 0.25, "target_update_period": 7.0}
    assert {k: float(v) for k, v in a.learner_hyper.items()} == {"huber_delta": 3.0}
    assert a.hyper.keys() == b.hyper.keys() and a.learner_hyper.keys() == b.learner_hyper.keys()
    assert (
        float(a.opt_state.hyperparams["learning_rate"])
        == float(b.opt_state.hyperparams["learning_rate"])
        == np.float32(1e-3)
    )
    assert float(a.opt_state.hyperparams["max_grad_norm"]) == 5.0


def test_a_forks_actor_gets_the_exploration_fields_it_names(monkeypatch):
    seen = {}

    def greedy_after(horizon, num_actions, *, end_e, exploration_fraction):
        seen.update(end_e=end_e, exploration_fraction=exploration_fraction)
        return epsilon_greedy_of(horizon, num_actions, start_e=end_e, end_e=end_e)

    monkeypatch.setitem(ACTORS, "greedy-after", greedy_after)
    cfg = counting_config(explore=ExplorationConfig(policy="greedy-after", end_e=0.2, exploration_fraction=0.4))
    actor = actor_from(cfg, 2)
    assert seen == {"end_e": 0.2, "exploration_fraction": 0.4}
    assert actor.hyperparameters["start_e"] == pytest.approx(0.2)
    assert make_actor("greedy-after", 10, 2, end_e=0.1, exploration_fraction=0.5).hyperparameters["end_e"] == 0.1


def test_a_learner_given_built_refuses_settings_for_a_learner_by_name():
    network = make_network(2, hidden_sizes=(4,))
    learner = make_agent(network, make_optimizer()).learner
    with pytest.raises(TypeError, match=r"learner settings \['double'\] are for a learner by name"):
        make_agent(network, make_optimizer(), learner, double=True)


def test_an_unknown_optimiser_is_refused_by_name():
    with pytest.raises(ValueError, match=r"name='sgd' is not an optimiser; choose 'adam' or 'rmsprop'"):
        make_optimizer(name="sgd")


def test_a_learner_that_takes_any_settings_gets_the_learners_fields_not_the_agents(monkeypatch):
    seen = {}

    def anything(q_values, **settings):
        seen.update(settings)
        return q_learning(q_values)

    monkeypatch.setitem(LEARNERS, "anything", anything)
    cfg = counting_config(agent=AgentConfig(learner="anything", double=True, tau=0.5))
    agent = agent_from(cfg, network_from(cfg, 2, (1,)))
    assert seen == {"double": True, "loss": "l2", "huber_delta": 1.0}
    state = agent.init(jax.random.key(0), np.zeros(1, np.float32))
    assert float(state.hyper["tau"]) == 0.5
