"""The public API (``jaxdqn.__all__``) resolves from ``jaxdqn`` itself, and the modules users
import by path (``jaxdqn.targets``, ``jaxdqn.policy``, ``jaxdqn.replay.sum_tree``, ...) stay there."""

import importlib

import pytest

import jaxdqn


@pytest.mark.parametrize("name", jaxdqn.__all__)
def test_every_api_name_resolves(name):
    assert getattr(jaxdqn, name) is not None


@pytest.mark.parametrize(
    "module, names",
    [
        ("jaxdqn.targets", ["q_learning", "double_q_learning", "n_step_target", "huber_loss", "l2_loss"]),
        ("jaxdqn.policy", ["epsilon_greedy", "anneal_schedule", "beta_schedule"]),
        ("jaxdqn.replay.sum_tree", ["init", "set", "get", "total", "sample", "find", "rebuild"]),
        ("jaxdqn.replay", ["make_replay", "Replay", "RESET", "pack_info"]),
        ("jaxdqn.agent", ["make_agent", "make_optimizer", "update", "make_network", "make_learner"]),
        ("jaxdqn.tabular", ["make_step", "value_iteration", "make_tabular_core"]),
        ("jaxdqn.core", ["make_core", "Core", "seed_keys"]),
    ],
)
def test_the_modules_users_import_keep_their_names(module, names):
    imported = importlib.import_module(module)
    assert all(hasattr(imported, name) for name in names)


def test_the_modules_that_moved_into_folders_are_still_the_packages_names():
    assert jaxdqn.sum_tree is jaxdqn.replay.sum_tree
    assert jaxdqn.make_replay is jaxdqn.replay.buffer.make_replay
    assert jaxdqn.make_agent is jaxdqn.agent.agent.make_agent
    assert jaxdqn.tabular.make_step is jaxdqn.tabular.methods.make_step


def test_runs_load_with_the_host_layer_on_first_use():
    assert jaxdqn.train.__module__ == "jaxdqn.host.training"
    with pytest.raises(AttributeError, match="has no attribute 'trian'"):
        jaxdqn.trian  # noqa: B018
