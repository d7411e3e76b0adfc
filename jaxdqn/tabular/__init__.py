"""Tabular Q-learning and its family: the methods over an ``[N, A]`` table per seed (``methods``:
Q-learning, SARSA, Expected SARSA, Double Q-learning, value iteration) and their seed-batched,
jitted programs (``programs``). ``jaxdqn.host.tabular`` steps the envs and runs them.

The names below are the package's public ones.
"""

from jaxdqn.tabular.methods import (
    ALGORITHMS,
    POLICIES,
    TabularState,
    Transition,
    acting_values,
    choose,
    init,
    learn,
    make_step,
    policy_probabilities,
    step,
    value_iteration,
)
from jaxdqn.tabular.programs import TabularCore, make_tabular_core

__all__ = [
    "ALGORITHMS",
    "POLICIES",
    "TabularCore",
    "TabularState",
    "Transition",
    "acting_values",
    "choose",
    "init",
    "learn",
    "make_step",
    "make_tabular_core",
    "policy_probabilities",
    "step",
    "value_iteration",
]
