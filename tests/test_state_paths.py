"""Each piece owns its hyperparameters as leaves of the member's state; ``state_paths.write`` is the
one way a sweep sets them, and ``STATE_PATHS`` the one map from config fields to those leaves."""

import dataclasses
from typing import NamedTuple

import envs_for_tests
import numpy as np
import pytest
from envs_for_tests import counting_config

from jaxdqn import core as core_lib
from jaxdqn import state_paths
from jaxdqn.builder import build_core
from jaxdqn.config import SWEEPABLE, ExplorationConfig, ReplayConfig
from jaxdqn.host.training import STATE_PATHS, member_values, sweep

envs_for_tests.register()


class Inner(NamedTuple):
    values: dict
    other: int


class Outer(NamedTuple):
    inner: Inner
    name: str


TREE = Outer(Inner({"a": 1.0, "b": 2.0}, 3), "x")


def test_write_replaces_only_the_named_leaves_and_leaves_the_tree_as_it_was():
    written = state_paths.write(TREE, {("inner", "values", "b"): 5.0, ("name",): "y"})
    assert written == Outer(Inner({"a": 1.0, "b": 5.0}, 3), "y")
    assert TREE.inner.values == {"a": 1.0, "b": 2.0}  # a new tree, the old one untouched
    assert state_paths.read(written, ("inner", "values", "b")) == 5.0


@pytest.mark.parametrize(
    "path, message",
    [
        (("inner", "values", "c"), r"inner.values.c: inner.values has no 'c' \(it has a, b\)"),
        (("outer",), r"outer: the state has no 'outer' \(it has inner, name\)"),
        (("inner", "other", "deeper"), r"inner.other.deeper: inner.other has no 'deeper' \(it has nothing\)"),
    ],
)
def test_a_path_that_is_not_in_the_tree_is_refused_naming_what_is(path, message):
    with pytest.raises(ValueError, match=message):
        state_paths.write(TREE, {path: 0.0})


def test_every_sweepable_field_has_a_state_path_and_each_path_is_a_leaf_of_a_run_that_reads_it():
    assert set(STATE_PATHS) == set(SWEEPABLE)
    keys = core_lib.member_keys(0, np.arange(1))
    replay = ReplayConfig(capacity=64, batch_size=8, prioritized=True)
    for policy in ("epsilon-greedy", "boltzmann", "value-noise"):
        core = build_core(counting_config(replay=replay, explore=ExplorationConfig(policy=policy)), 2, 1, (1,))
        state = core.init(keys, np.zeros(1, np.float32))
        for name, path in STATE_PATHS.items():
            if path is None or (path[0] == "actor_hyper" and name not in core.actor.hyperparameters):
                continue  # read on the host, or another actor's value
            leaf = state_paths.read(state, path)
            assert (leaf.shape, leaf.dtype) == ((1,), np.float32), name


def test_each_actor_holds_exactly_its_schedules_values():
    expected = {
        "epsilon-greedy": {"start_e", "end_e", "exploration_fraction"},
        "boltzmann": {"start_temperature", "end_temperature", "exploration_fraction"},
        "value-noise": {"start_eta", "end_eta", "exploration_fraction"},
    }
    for policy, names in expected.items():
        core = build_core(counting_config(explore=ExplorationConfig(policy=policy)), 2, obs_shape=(1,))
        assert set(core.actor.hyperparameters) == names
        assert all(STATE_PATHS[name] == ("actor_hyper", name) for name in names)


def test_member_values_give_each_member_its_settings_value_setting_major():
    cfg = counting_config(num_seeds=2)
    values = member_values(
        cfg, [{"learning_rate": 1e-3, "max_grad_norm": None}, {"learning_rate": 1e-2, "max_grad_norm": 5}]
    )
    np.testing.assert_array_equal(values[STATE_PATHS["learning_rate"]], np.float32([1e-3, 1e-3, 1e-2, 1e-2]))
    np.testing.assert_array_equal(values[STATE_PATHS["max_grad_norm"]], np.float32([np.inf, np.inf, 5, 5]))


@pytest.mark.parametrize(
    "setting, message",
    [
        (
            {"start_temperature": 0.5},
            r"actor_hyper has no 'start_temperature' \(it has start_e, end_e, exploration_fraction\)",
        ),
        ({"alpha": 0.5}, r"replay_hyper has no 'alpha' \(it has gamma\)"),
        ({"momentum": 0.9}, r"settings name 'momentum', which is not a sweepable hyperparameter"),
    ],
)
def test_a_sweep_of_a_value_no_piece_of_the_run_reads_is_refused_by_name(setting, message):
    cfg = dataclasses.replace(counting_config(), total_steps=20)
    with pytest.raises(ValueError, match=message):
        sweep(cfg, [setting], progress=False)
