"""Tabular Q-learning and its family (``jaxdqn.tabular``, ``jaxdqn tabular``), checked against
value iteration and hand-computed updates, not against themselves; Sutton and Barto's cliff
walking (Example 6.6) and maximization bias (Figure 6.5); DQN on Discrete observations."""

import json
import re

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from jaxdqn import cli, tabular
from jaxdqn.config import ExplorationConfig, LoopConfig, NetworkConfig, ReplayConfig, TabularConfig, TrainConfig
from jaxdqn.host import toy_envs
from jaxdqn.host.tabular import EVAL_STEP_LIMIT, train_tabular
from jaxdqn.presets import get_tabular_preset

toy_envs.register()


def deterministic_lake_model():
    with gym.make("jaxdqn/FrozenLakeDeterministic-v1") as env:
        return env.unwrapped.P


def test_value_iteration_gives_the_discounted_shortest_path_on_the_deterministic_lake():
    """From each state of the 4x4 lake the best return is ``gamma ** (d - 1)``, ``d`` the moves to
    the goal around the holes; holes and the goal are terminal (value 0)."""
    q = tabular.value_iteration(deterministic_lake_model(), 0.9)
    distance = {0: 6, 1: 5, 2: 4, 3: 5, 4: 5, 6: 3, 8: 4, 9: 3, 10: 2, 13: 2, 14: 1}
    for state, d in distance.items():
        np.testing.assert_allclose(q[state].max(), 0.9 ** (d - 1), rtol=1e-9)
    for terminal in (5, 7, 11, 12, 15):
        np.testing.assert_array_equal(q[terminal], 0.0)
    np.testing.assert_allclose(q[14, 2], 1.0)  # right from 14 reaches the goal
    np.testing.assert_allclose(q[14, 0], 0.9 * q[13].max())  # left moves to 13


def test_value_iteration_satisfies_the_bellman_optimality_equation_on_a_stochastic_model():
    with gym.make("FrozenLake-v1") as env:
        P = env.unwrapped.P
    q = tabular.value_iteration(P, 0.95)
    for s in P:
        for a in P[s]:
            backup = sum(p * (r + 0.95 * (1 - done) * q[s2].max()) for p, s2, r, done in P[s][a])
            np.testing.assert_allclose(q[s, a], backup, atol=1e-9)


def test_q_learning_on_the_deterministic_lake_reaches_q_star_where_its_policy_goes():
    cfg = TabularConfig(
        env_id="jaxdqn/FrozenLakeDeterministic-v1",
        num_seeds=4,
        total_steps=20_000,
        gamma=0.9,
        alpha=0.5,
        start_e=1.0,  # off-policy: a uniform behaviour visits every pair, Q-learning still learns Q*
        end_e=1.0,
        eval_every=0,
        eval_episodes=1,
    )
    result = train_tabular(cfg, progress=False, report=True)
    error = result.summary["q_error"]
    assert max(error["visited_states"]) < 1e-3, error
    assert error["visited_count"] == [6] * 4  # the states of a 6-move shortest path, the goal excluded
    assert result.summary["final_eval_return"] == [1.0] * 4


def one_step(algo, q_row_next, transition, u, value=0.0, kind="epsilon-greedy", q_b=None):
    """One ``tabular.step`` of a 3-state, 2-action table whose successor row is ``q_row_next``."""
    state = tabular.init(3, 2, algo)
    state = state._replace(q=state.q.at[1].set(jnp.asarray(q_row_next, jnp.float32)))
    if q_b is not None:
        state = state._replace(q_b=jnp.asarray(q_b, jnp.float32))
    fn = tabular.make_step(algo, kind, np.ones((3, 2), bool), gamma=0.9, alpha=0.5)
    return fn(state, transition, jnp.asarray(u, jnp.float32), jnp.float32(value))


# from state 0, action 1, reward 1, not terminated, to state 1; a real transition
TRANSITION = tabular.Transition(
    jnp.int32(0), jnp.int32(1), jnp.float32(1.0), jnp.bool_(False), jnp.int32(1), jnp.bool_(True)
)


@pytest.mark.parametrize(
    "algo, u, value, expected",
    [
        # r + 0.9 * max(2, 4) = 4.6; Q(0, 1) = 0 + 0.5 * 4.6
        ("q-learning", [0.9, 0.0, 0.0, 0.0], 0.0, 2.3),
        # SARSA with a' = 0 (u[0] < epsilon = 1 explores, u[1] = 0.1 picks action 0): 1 + 0.9 * 2
        ("sarsa", [0.0, 0.1, 0.0, 0.0], 1.0, 0.5 * 2.8),
        # Expected SARSA at epsilon 0.5: pi = (0.25, 0.75): 1 + 0.9 * (0.5 + 3.0)
        ("expected-sarsa", [0.9, 0.0, 0.0, 0.0], 0.5, 0.5 * (1 + 0.9 * 3.5)),
    ],
)
def test_each_update_matches_its_hand_computed_value(algo, u, value, expected):
    state, action = one_step(algo, [2.0, 4.0], TRANSITION, u, value)
    np.testing.assert_allclose(float(state.q[0, 1]), expected, rtol=1e-6)
    assert int(state.visits[0, 1]) == 1 and int(state.step) == 1
    assert int(action) == (0 if algo == "sarsa" else 1)  # the greedy action of row [2, 4] is 1


def test_double_q_updates_the_table_its_coin_picks_with_the_other_tables_value():
    q_b = np.zeros((3, 2), np.float32)
    q_b[1] = [10.0, -10.0]
    # Q_A's row 1 is [2, 4]: it picks action 1, which Q_B values at -10: 1 + 0.9 * -10 = -8
    state, _ = one_step("double-q", [2.0, 4.0], TRANSITION, [0.9, 0.0, 0.2, 0.0], q_b=q_b)
    np.testing.assert_allclose(float(state.q[0, 1]), 0.5 * -8.0)
    assert float(state.q_b[0, 1]) == 0.0
    # coin >= 0.5: Q_B picks action 0 at row 1, which Q_A values at 2: 1 + 0.9 * 2 = 2.8
    state, _ = one_step("double-q", [2.0, 4.0], TRANSITION, [0.9, 0.0, 0.7, 0.0], q_b=q_b)
    np.testing.assert_allclose(float(state.q_b[0, 1]), 0.5 * 2.8)
    assert float(state.q[0, 1]) == 0.0


def test_a_reset_step_changes_no_table():
    state, _ = one_step("q-learning", [2.0, 4.0], TRANSITION._replace(learn=jnp.bool_(False)), [0.9, 0.0, 0.0, 0.0])
    assert float(jnp.abs(state.q[0]).max()) == 0.0 and int(state.visits.sum()) == 0


def test_greedy_ties_and_exploration_are_uniform_over_the_valid_actions():
    valid = jnp.array([True, False, True, True])
    q = jnp.array([1.0, 5.0, 1.0, 0.0])  # action 1 is masked: the greedy ties are 0 and 2
    u = jax.random.uniform(jax.random.key(0), (40_000, 4))
    greedy = jax.vmap(lambda u: tabular.choose("epsilon-greedy", q, valid, 0.0, u))(u)
    counts = np.bincount(np.asarray(greedy), minlength=4)
    assert counts[1] == counts[3] == 0 and scipy.stats.chisquare(counts[[0, 2]]).pvalue > 1e-3
    explore = jax.vmap(lambda u: tabular.choose("epsilon-greedy", q, valid, 1.0, u))(u)
    counts = np.bincount(np.asarray(explore), minlength=4)
    assert counts[1] == 0 and scipy.stats.chisquare(counts[[0, 2, 3]]).pvalue > 1e-3
    probabilities = tabular.policy_probabilities("epsilon-greedy", q, valid, 0.3)
    np.testing.assert_allclose(np.asarray(probabilities), [0.1 + 0.35, 0.0, 0.1 + 0.35, 0.1], rtol=1e-6)


def episodes_by_seed(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    by_seed: dict[int, list[dict]] = {}
    for row in rows:
        if "episodic_return" in row:
            by_seed.setdefault(row["seed"], []).append(row)
    return by_seed


@pytest.mark.slow
def test_cliff_walking_reproduces_sutton_and_barto_example_6_6(tmp_path):
    """epsilon 0.1, alpha 0.5, undiscounted: Q-learning learns the path along the cliff (-13)
    in every seed, SARSA a safer one further up (-15 or -17) in most, and online SARSA earns
    more. With the constant step size SARSA's values stay noisy, so in some seeds its greedy
    policy circles between two states of a safer row (the evaluation cuts it at
    ``EVAL_STEP_LIMIT`` steps): never the cliff path."""
    results = {}
    for algo in ("q-learning", "sarsa"):
        cfg = get_tabular_preset("cliffwalking")
        cfg = TabularConfig(**{**cfg.__dict__, "algo": algo, "num_seeds": 8, "out": str(tmp_path / algo)})
        results[algo] = train_tabular(cfg, progress=False)
    assert results["q-learning"].summary["final_eval_return"] == [-13.0] * 8
    sarsa = results["sarsa"].summary["final_eval_return"]
    safer = [r in (-15.0, -17.0) for r in sarsa]
    assert sum(safer) >= 5 and all(ok or r == -EVAL_STEP_LIMIT for ok, r in zip(safer, sarsa, strict=True)), sarsa
    online = {}
    for algo in results:
        by_seed = episodes_by_seed(tmp_path / algo)
        online[algo] = np.mean([np.mean([r["episodic_return"] for r in rows[100:]]) for rows in by_seed.values()])
    assert online["sarsa"] > online["q-learning"] + 10, online


def left_share(run_dir, episodes: int) -> np.ndarray:
    """``[episodes]`` the share of seeds whose episode k went left at A (two steps long)."""
    by_seed = episodes_by_seed(run_dir)
    return np.mean([[row["episodic_length"] == 2 for row in rows[:episodes]] for rows in by_seed.values()], axis=0)


def test_double_q_learning_shows_less_maximization_bias_than_q_learning(tmp_path):
    """Sutton and Barto's Figure 6.5: epsilon 0.1, alpha 0.1, gamma 1. Q-learning goes left from
    A far more often than the 5% of the optimal epsilon-greedy policy early on; Double Q-learning
    much less."""
    shares = {}
    for algo in ("q-learning", "double-q"):
        cfg = TabularConfig(
            env_id="jaxdqn/MaximizationBias-v0",
            algo=algo,
            num_seeds=150,
            total_steps=400,
            gamma=1.0,
            alpha=0.1,
            start_e=0.1,
            end_e=0.1,
            eval_every=0,
            eval_episodes=1,
            out=str(tmp_path / algo),
        )
        train_tabular(cfg, progress=False)
        shares[algo] = left_share(tmp_path / algo, 100)
    assert shares["q-learning"][5:30].mean() > 0.6
    assert shares["double-q"][5:30].mean() < shares["q-learning"][5:30].mean() - 0.25
    assert shares["double-q"][60:].mean() < 0.25


def test_the_maximization_bias_env_refuses_an_action_state_a_does_not_have():
    with gym.make("jaxdqn/MaximizationBias-v0") as env:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"action=5 is invalid in state A: choose 0 \(left\) or 1 \(right\)"):
            env.step(5)


def test_the_tabular_command_writes_a_run_that_eval_and_plot_read(tmp_path, capsys):
    out = tmp_path / "lake"
    args = ["tabular", "--preset", "frozenlake-deterministic", "--num-seeds", "2", "--total-steps", "3000"]
    assert cli.main([*args, "--eval-every", "1000", "--out", str(out), "--report"]) == 0
    printed = capsys.readouterr().out
    assert "final greedy return over 2 seeds" in printed and "max |Q - Q*| per seed" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["final_eval_return"]) == 2 and "q_error" in summary
    assert np.load(out / "tables.npy").shape == (2, 16, 4)
    evals = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if "eval_return" in line]
    assert sorted({row["step"] for row in evals}) == [1000, 2000, 3000]
    assert cli.main(["eval", str(out), "--episodes", "3"]) == 0
    assert "over 2 seeds" in capsys.readouterr().out
    assert cli.main(["plot", str(out), "--out", str(tmp_path / "lake.png")]) == 0


@pytest.mark.parametrize(
    "args, match",
    [
        (["--env-id", "CartPole-v1"], r"observes Box.*jaxdqn tabular needs Discrete observations"),
        (["--algo", "td-lambda"], r"--algo"),
        (["--preset", "frozen"], r"preset='frozen' is unknown. Did you mean 'frozenlake'"),
    ],
)
def test_bad_tabular_input_is_refused_by_name(args, match, capsys):
    assert cli.main(["tabular", "--total-steps", "10", *args]) == 2
    assert re.search(match, capsys.readouterr().err)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(alpha=0.0), r"alpha=0.0 is invalid: must be a finite number in \(0.0, 1.0\]"),
        (dict(schedule="exponential", end_e=0.0), r"end_e=0.0 is invalid: an exponential schedule needs start_e and"),
        (dict(alpha_exponent=2.0), r"alpha_exponent=2.0 is invalid: must be a finite number in \[0.0, 1.0\]"),
        (dict(num_seeds=0), r"num_seeds=0 is invalid: must be an integer >= 1"),
    ],
)
def test_the_tabular_config_refuses_bad_values_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TabularConfig(**kwargs)


@pytest.mark.slow
def test_dqn_learns_the_deterministic_lake_from_one_hot_observations():
    from jaxdqn.host.training import train

    cfg = TrainConfig(
        env_id="jaxdqn/FrozenLakeDeterministic-v1",
        num_seeds=4,
        total_steps=20_000,
        network=NetworkConfig(hidden_sizes=(64,)),
        replay=ReplayConfig(capacity=20_000, batch_size=64),
        explore=ExplorationConfig(start_e=1.0, end_e=0.05, exploration_fraction=0.5),
        loop=LoopConfig(learning_starts=1_000, train_freq=4, eval_every=0, eval_episodes=5),
    )
    result = train(cfg, progress=False)
    assert result.state.replay.obs.dtype == jnp.int32  # the replay keeps the state's index
    assert result.summary["final_eval_return"] == [1.0] * 4


def test_a_nan_reward_stops_a_tabular_run_naming_the_step_and_seed(monkeypatch):
    from jaxdqn.host.loop import NonFiniteError

    original = toy_envs.MaximizationBias.step

    def nan_from_b(self, action):  # B's rewards become NaN
        obs, reward, terminated, truncated, info = original(self, action)
        return obs, float("nan") if reward != 0.0 else reward, terminated, truncated, info

    monkeypatch.setattr(toy_envs.MaximizationBias, "step", nan_from_b)
    cfg = TabularConfig(env_id="jaxdqn/MaximizationBias-v0", num_seeds=2, total_steps=50, eval_every=0, eval_episodes=1)
    with pytest.raises(NonFiniteError, match=r"non-finite reward at env step \d+ in seed \d"):
        train_tabular(cfg, progress=False)
