"""Red flags (``jaxdqn.host.red_flags``): the settings checks, the live checks on rows, the
reward transforms that the fixes name, and ``jaxdqn doctor``."""

import dataclasses
import json
import math
from pathlib import Path

import envs_for_tests
import gymnasium as gym
import numpy as np
import pytest
from envs_for_tests import counting_config, whole_and_resumed

from jaxdqn.cli import main
from jaxdqn.config import AgentConfig, EnvConfig, ExplorationConfig, LoopConfig, OptimizerConfig, ReplayConfig
from jaxdqn.host import red_flags
from jaxdqn.host.red_flags import CHECKLIST, Monitor, mean_return_to_go, settings_flags
from jaxdqn.host.rewards import RewardStats, RewardTransform
from jaxdqn.host.training import train
from jaxdqn.presets import PRESETS, get_preset

VECTOR = ((4,), np.float32, 1)
ATARI = ((84, 84, 4), np.uint8, 4)
MINATAR = ((10, 10, 4), np.bool_, 1)
envs_for_tests.register()


def names(rows):
    return [row["red_flag"] for row in rows]


def observation_for(preset: str):
    if preset in ("atari", "rainbow-atari"):
        return ATARI
    return MINATAR if "minatar" in preset else VECTOR


@pytest.mark.parametrize("preset", list(PRESETS))
def test_no_preset_raises_a_settings_flag(preset):
    assert settings_flags(get_preset(preset), *observation_for(preset)) == []


def with_(preset="cartpole", **sections):
    cfg = get_preset(preset)
    return dataclasses.replace(
        cfg, **{name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in sections.items()}
    )


@pytest.mark.parametrize(
    ("cfg", "observed", "flag", "evidence"),
    [
        (with_(replay={"capacity": 100_000}), ((36, 36, 1), np.uint8, 1), "single-frame", "(36, 36, 1) uint8"),
        (with_(replay={"capacity": 100_000}), ((84, 84), np.uint8, 1), "single-frame", "(84, 84)"),
        (with_(agent={"target_network": False}), VECTOR, "no-target-network", "target_network=False"),
        (
            with_(agent={"target_update_period": 1, "tau": 1.0}),
            VECTOR,
            "no-target-network",
            "target_update_period=1 with tau=1.0",
        ),
        (with_(replay={"capacity": 5_000}), VECTOR, "small-replay", "5,000 rows per seed is below 10,000"),
        (with_("atari", replay={"capacity": 50_000}), ATARI, "small-replay", "below 100,000 (for pixel"),
        (with_(replay={"mode": "latest"}), VECTOR, "small-replay", "newest 128 transitions only"),
        (with_(optim={"learning_rate": 0.01}), VECTOR, "high-learning-rate", "adam learning_rate=0.01 is above"),
        (with_(explore={"start_e": 0.1, "end_e": 0.1}), VECTOR, "no-exploration-decay", "start_e=0.1 equals end_e"),
        (
            with_(explore={"policy": "boltzmann", "start_temperature": 0.5, "end_temperature": 0.5}),
            VECTOR,
            "no-exploration-decay",
            "start_temperature=0.5",
        ),
        (
            with_(explore={"exploration_fraction": 0.01}),
            VECTOR,
            "fast-exploration-decay",
            "5,000 of 500,000 steps (1.0%)",
        ),
        (with_(replay={"batch_size": 8}), VECTOR, "batch-size", "batch_size=8 is outside 16..256"),
        (with_(replay={"batch_size": 512, "capacity": 10_000}), VECTOR, "batch-size", "512"),
    ],
)
def test_each_settings_flag_fires_with_its_evidence(cfg, observed, flag, evidence):
    rows = settings_flags(cfg, *observed)
    assert names(rows) == [flag]
    assert evidence in rows[0]["evidence"]
    assert rows[0]["fix"] == red_flags.FLAGS[flag].fix and rows[0]["step"] == 0


def test_noisy_nets_need_no_epsilon_and_a_long_decay_is_no_flag():
    assert settings_flags(get_preset("rainbow"), *VECTOR) == []  # epsilon 0 -> 0, noisy layers explore
    # the MinAtar paper's 100k-step decay is 2% of 5M steps, but long enough
    assert settings_flags(with_("minatar", explore={"exploration_fraction": 0.02}), *MINATAR) == []


def test_the_checklist_is_complete_and_the_docs_page_walks_it_in_order():
    assert len({flag.name for flag in CHECKLIST}) == len(CHECKLIST)
    assert all(flag.what and flag.why and flag.fix for flag in CHECKLIST)
    page = (Path(__file__).resolve().parents[1] / "docs" / "debugging.md").read_text()
    positions = [page.find(f"### `{flag.name}`") for flag in CHECKLIST]
    assert all(p >= 0 for p in positions), [f.name for f, p in zip(CHECKLIST, positions) if p < 0]
    assert positions == sorted(positions)


@pytest.mark.parametrize("gamma", [0.9, 0.99, 1.0])
@pytest.mark.parametrize("length", [1, 7, 200])
def test_the_mean_return_to_go_of_a_constant_reward_is_exact(gamma, length):
    rewards = np.full(length, 0.5)
    to_go = [sum(rewards[k] * gamma ** (k - t) for k in range(t, length)) for t in range(length)]
    assert mean_return_to_go(rewards.sum(), length, gamma) == pytest.approx(np.mean(to_go))


def metric(step, seed=0, q_max=1.0, q_mean=0.5, loss=0.1, q_state_std=0.2):
    return {"step": step, "seed": seed, "loss": loss, "q_max": q_max, "q_mean": q_mean, "q_state_std": q_state_std}


def episode(step, seed=0, episodic_return=20.0, length=20):
    return {"step": step, "seed": seed, "episodic_return": episodic_return, "episodic_length": length}


def monitor(num_seeds=1, **sections):
    cfg = with_(**sections)
    return Monitor(cfg, [(None, s) for s in range(num_seeds)], [cfg.replay.gamma] * num_seeds)


def ones(num_seeds=1, low=1.0, high=1.0, rms=None):
    """``Monitor.observe``'s reward statistics: 100 rewards per member in ``[low, high]``."""
    rms = max(abs(low), abs(high)) if rms is None else rms
    return np.tile([low, high, 100 * rms**2, 100.0], (num_seeds, 1))


def test_divergence_fires_beyond_the_bound_once_per_seed():
    m = monitor(num_seeds=2)
    # rewards in [1, 1] at gamma 0.99: every value lies in [0, 100]; flagged beyond 200
    rows = [metric(1000, 0, q_max=150.0), metric(1000, 1, q_max=250.0)]
    assert [(r["seed"], r["red_flag"]) for r in m.observe(rows, ones(2))] == [(1, "divergence")]
    assert m.observe([metric(2000, 1, q_max=1e6)], ones(2)) == []  # once per seed
    flagged = m.observe([metric(2000, 0, q_mean=-150.0)], ones(2))
    assert names(flagged) == ["divergence"] and "-150" in flagged[0]["evidence"]


def test_divergence_fires_on_geometric_growth_outside_the_bound():
    m = monitor()
    rows = [metric(1000 * i, q_max=q) for i, q in enumerate([12.0, 26.0, 55.0, 120.0], 1)]
    assert names(m.observe(rows, ones())) == ["divergence"]
    healthy = monitor()  # the same doubling inside the bound is learning, not divergence
    assert healthy.observe([metric(1000 * i, q_max=q) for i, q in enumerate([6.0, 12.0, 25.0, 51.0], 1)], ones()) == []


def test_no_bound_no_divergence_before_the_first_reward():
    m = monitor()
    assert m.observe([metric(1000, q_max=5.0)], ones(low=0.0, high=0.0)) == []
    assert m.observe([metric(2000, q_max=5.0)], np.array([[np.nan, np.nan, 0.0, 0.0]])) == []


def test_large_rewards_fire_when_their_root_mean_square_is_above_100():
    m = monitor()  # LunarLander: rare +-100 landings and crashes, small rewards otherwise
    assert m.observe([metric(1000)], ones(low=-100.0, high=120.0, rms=10.0)) == []
    flagged = m.observe([metric(2000)], ones(low=-250.0, high=3.0, rms=150.0))
    assert names(flagged) == ["large-rewards"] and "root mean square is 150" in flagged[0]["evidence"]


def test_narrow_support_fires_when_the_returns_leave_a_distributional_support():
    """CartPole's episodes of 100 steps at gamma 0.99 have a mean discounted return-to-go of 37:
    outside C51's default [-10, 10], inside the ``c51`` preset's [-100, 100]; a scalar head has no
    support to check."""
    g = mean_return_to_go(100.0, 100, 0.99)
    episodes = [episode(100 * i, episodic_return=100.0, length=100) for i in range(1, 6)]
    narrow = monitor(network={"distributional": True})
    assert narrow.observe([*episodes[:4], metric(450)], ones()) == []  # 4 episodes: too few to judge
    flagged = narrow.observe([episodes[4], metric(550)], ones())
    assert names(flagged) == ["narrow-support"] and flagged[0]["step"] == 550
    assert f"averaged {g:.4g}, outside the support [-10, 10]" in flagged[0]["evidence"]
    assert narrow.observe([metric(650)], ones()) == []  # once per seed
    wide = monitor(network={"distributional": True, "v_min": -100.0, "v_max": 100.0})
    assert wide.observe([*episodes, metric(550)], ones()) == []
    below = monitor(network={"distributional": True, "v_min": 0.0, "v_max": 100.0})
    losing = [episode(100 * i, episodic_return=-100.0, length=100) for i in range(1, 6)]
    assert names(below.observe([*losing, metric(550)], ones(low=-1.0, high=-1.0))) == ["narrow-support"]
    assert monitor().observe([*episodes, metric(550)], ones()) == []


def test_wide_support_fires_from_half_the_run_when_the_returns_stay_within_half_a_gap_of_zero():
    """Episodes of 100 steps returning 1 have a mean discounted return-to-go of about 0.4: within
    half the gap of 4 between [-100, 100]'s 51 atoms; episodes returning 5 (1.9) are not within
    half of [-10, 10]'s gap of 0.4. Judged only from half the run's 1,000 steps, and not before
    any reward."""
    g = mean_return_to_go(1.0, 100, 0.99)
    assert 0.3 < g < 0.5

    def support_monitor(v_max: float) -> Monitor:
        cfg = with_(network={"distributional": True, "v_min": -v_max, "v_max": v_max})
        return Monitor(dataclasses.replace(cfg, total_steps=1_000), [(None, 0)], [0.99])

    sparse = [episode(50 * i, episodic_return=1.0, length=100) for i in range(1, 6)]
    wide = support_monitor(100.0)
    assert wide.observe([*sparse, metric(450)], ones()) == []  # before half the run
    flagged = wide.observe([metric(500)], ones())
    assert names(flagged) == ["wide-support"] and flagged[0]["step"] == 500
    assert (
        f"averaged at most {g:.3g} in size: {g / 4:.2g} of the gap of 4 between the 51 atoms" in flagged[0]["evidence"]
    )
    richer = [episode(50 * i, episodic_return=5.0, length=100) for i in range(1, 6)]
    assert support_monitor(10.0).observe([*richer, metric(500)], ones()) == []  # 1.9: 4.7 gaps of 0.4
    assert support_monitor(10.0).observe([*sparse, metric(500)], ones()) == []  # about one gap of 0.4
    assert names(support_monitor(30.0).observe([*sparse, metric(500)], ones())) == ["wide-support"]  # a third of 1.2
    nothing = [episode(50 * i, episodic_return=0.0, length=100) for i in range(1, 6)]
    assert support_monitor(100.0).observe([*nothing, metric(500)], ones()) == []  # no reward yet: not judged
    scalar = Monitor(dataclasses.replace(with_(), total_steps=1_000), [(None, 0)], [0.99])
    assert scalar.observe([*sparse, metric(500)], ones()) == []


def test_overestimation_needs_a_10x_gap_for_two_logs_inside_the_bound():
    rewards = ones(low=0.0, high=3.0)  # values in [0, 300]: a gap must exceed 30
    episodes = [episode(100 * i, episodic_return=10.0, length=10) for i in range(1, 7)]
    g = mean_return_to_go(10.0, 10, 0.99)
    q_high = 11 * g + 30
    m = monitor()
    assert m.observe([*episodes, metric(1000, q_max=q_high, q_mean=q_high)], rewards) == []
    flagged = m.observe([metric(2000, q_max=q_high, q_mean=q_high)], rewards)
    assert names(flagged) == ["overestimation"] and "x the discounted return-to-go" in flagged[0]["evidence"]
    below = monitor()
    rows = [*episodes, *(metric(1000 * i, q_max=9 * g, q_mean=9 * g) for i in range(1, 5))]
    assert below.observe(rows, rewards) == []
    beyond = monitor()  # above the bound it is divergence, not overestimation
    rows = [*episodes, *(metric(1000 * i, q_max=250.0, q_mean=310.0) for i in range(1, 5))]
    assert names(beyond.observe(rows, rewards)) == []


def test_q_collapsed_fires_on_constant_values_and_on_values_stuck_near_zero():
    dead = monitor()
    rows = [episode(10 * i) for i in range(1, 6)]
    rows += [metric(1000 * i, q_max=17.25, q_mean=11.5, q_state_std=0.0) for i in range(1, 6)]
    flagged = dead.observe(rows, ones())
    assert names(flagged) == ["q-collapsed"] and "same Q-values" in flagged[0]["evidence"]
    stuck = monitor()
    rows = [episode(10 * i) for i in range(1, 6)]
    rows += [metric(1000 * i, q_max=0.2, q_mean=-0.03) for i in range(1, 6)]
    flagged = stuck.observe(rows, ones())
    assert names(flagged) == ["q-collapsed"] and "near zero" in flagged[0]["evidence"]
    learning = monitor()
    rows = [episode(10 * i) for i in range(1, 6)]
    rows += [metric(1000 * i, q_max=0.2 * i, q_mean=0.2 * i) for i in range(1, 6)]
    assert learning.observe(rows, ones()) == []  # 1.0 at the 5th log: above 5% of 15.8


def test_loss_rising_needs_two_orders_to_above_a_tenth_of_the_values_range():
    """Rewards in [1, 1] at gamma 0.99: values in [0, 100]; the l2 loss of an error of 10 is 50."""
    m = monitor()
    losses = [0.5, 0.5, 0.5, 1.0, 5.0, 20.0, 40.0, 60.0, 80.0, 90.0]
    flagged = m.observe([metric(1000 * i, loss=x) for i, x in enumerate(losses, 1)], ones())
    assert names(flagged) == ["loss-rising"] and "rose from 0.5 to 80" in flagged[0]["evidence"]
    fitting = monitor()  # 100x while the values grow from 0: a healthy CartPole's loss
    losses = [0.02, 0.02, 0.02, 0.1, 0.5, 1.0, 2.0, 4.0, 5.0, 6.0]
    assert fitting.observe([metric(1000 * i, loss=x) for i, x in enumerate(losses, 1)], ones()) == []
    c51 = monitor(network={"distributional": True})  # a cross-entropy is bounded
    losses = [0.5, 0.5, 0.5, *([90.0] * 7)]
    assert c51.observe([metric(1000 * i, loss=x) for i, x in enumerate(losses, 1)], ones()) == []


def evaluation(step, value, seed=0, std=0.0):
    return {"step": step, "seed": seed, "eval_return": value, "eval_return_std": std}


def test_collapse_fires_when_the_latest_two_evaluations_lost_three_quarters_of_the_best_gain():
    m = monitor()
    rows = [episode(10 * i, episodic_return=20.0) for i in range(1, 11)]
    rows += [evaluation(1000, 150.0), evaluation(2000, 500.0), evaluation(3000, 100.0)]
    assert m.observe(rows, ones()) == []
    flagged = m.observe([evaluation(4000, 60.0)], ones())  # kept: 20 + 0.25 * 480 = 140
    assert names(flagged) == ["collapse"] and "500 fell to 100 and then 60" in flagged[0]["evidence"]
    dip = monitor()  # one bad evaluation between good ones is no collapse
    rows = [episode(10 * i, episodic_return=20.0) for i in range(1, 11)]
    rows += [evaluation(1000 * i, v) for i, v in enumerate([500.0, 60.0, 500.0, 400.0], 1)]
    assert dip.observe(rows, ones()) == []
    never = monitor()  # a run that never learned cannot collapse
    rows = [episode(10 * i, episodic_return=20.0) for i in range(1, 11)]
    rows += [evaluation(1000 * i, v) for i, v in enumerate([9.0, 25.0, 9.0, 9.0], 1)]
    assert never.observe(rows, ones()) == []


def test_collapse_needs_a_fall_beyond_the_evaluations_noise():
    # the best mean 0.9 of 10 episodes, then 0.2 and 0.1: below a quarter of the gain (0.225)
    def run(stds):
        m = monitor(loop={"eval_episodes": 10})
        rows = [episode(10 * i, episodic_return=0.0) for i in range(1, 11)]
        rows += [evaluation(1000 * i, v, std=d) for i, (v, d) in enumerate(zip([0.4, 0.9, 0.2, 0.1], stds), 1)]
        return names(m.observe(rows, ones()))

    assert run([0.49, 0.3, 0.4, 0.3]) == ["collapse"]  # falls of 0.7 and 0.8 against 2 x 0.16 and 2 x 0.13
    assert run([0.49, 1.5, 1.5, 1.5]) == []  # the same means of returns spread 5x as far: 2 x 0.67
    noisy = monitor(loop={"eval_episodes": 1})  # one episode each: a standard error of the full std
    rows = [episode(10 * i, episodic_return=0.0) for i in range(1, 11)]
    rows += [evaluation(1000 * i, v, std=0.3) for i, v in enumerate([0.4, 0.9, 0.2, 0.1], 1)]
    assert noisy.observe(rows, ones()) == []  # 0.8 < 2 x 0.42


def test_a_replayed_monitor_flags_as_the_unbroken_one():
    rows = [episode(10 * i) for i in range(1, 6)]
    rows += [metric(1000 * i, q_max=0.2, q_mean=-0.03) for i in range(1, 8)]
    whole = monitor()
    flagged = [*whole.observe(rows[:8], ones()), *whole.observe(rows[8:], ones())]
    resumed = monitor()
    resumed.replay(rows[:8] + [r for r in flagged if r["step"] <= rows[7]["step"]])
    assert flagged == [r for r in flagged if r["step"] <= rows[7]["step"]] + resumed.observe(rows[8:], ones())


def test_rows_of_a_sweep_are_told_apart_by_setting():
    cfg = with_()
    m = Monitor(cfg, [(0, 0), (1, 0)], [0.99, 0.99])
    flagged = m.observe([{**metric(1000, q_max=500.0), "setting": 1}], ones(2))
    assert [(r["setting"], r["seed"], r["red_flag"]) for r in flagged] == [(1, 0, "divergence")]


# --- the reward transforms


def test_normalisation_is_gymnasiums_normalize_reward_per_seed():
    rng = np.random.default_rng(0)
    rewards = rng.normal(3.0, 5.0, size=(60, 2)).astype(np.float32)
    terminated = rng.uniform(size=(60, 2)) < 0.1
    transform = RewardTransform(EnvConfig(normalize_reward=True), 0.99, (2, 1))
    ours = np.stack(
        [transform(r[:, None], t[:, None], np.zeros((2, 1), bool))[:, 0] for r, t in zip(rewards, terminated)]
    )
    for seed in range(2):
        wrapper = gym.wrappers.NormalizeReward(gym.make("CartPole-v1"), gamma=0.99)
        for k in range(60):  # the wrapper's own arithmetic, fed the same rewards and ends
            wrapper.discounted_reward = wrapper.discounted_reward * wrapper.gamma * (1 - terminated[k, seed]) + float(
                rewards[k, seed]
            )
            wrapper.return_rms.update(wrapper.discounted_reward)
            expected = rewards[k, seed] / np.sqrt(wrapper.return_rms.var + wrapper.epsilon)
            assert ours[k, seed] == pytest.approx(float(np.squeeze(expected)), rel=1e-5)


def test_scale_then_clip_and_reset_steps_change_no_statistic():
    transform = RewardTransform(EnvConfig(reward_scale=0.1, reward_clip=2.5), 0.99, (1, 2))
    out = transform(np.array([[10.0, 40.0]], np.float32), np.zeros((1, 2), bool), np.zeros((1, 2), bool))
    np.testing.assert_allclose(out, [[1.0, 2.5]])
    normalised = RewardTransform(EnvConfig(normalize_reward=True), 0.99, (1, 2))
    before = normalised.state().copy()
    normalised(np.zeros((1, 2), np.float32), np.zeros((1, 2), bool), np.ones((1, 2), bool))
    np.testing.assert_array_equal(normalised.state(), before)
    other = RewardTransform(EnvConfig(normalize_reward=True), 0.99, (1, 2))
    other.load(before)
    np.testing.assert_array_equal(other.state(), before)


def test_the_reward_statistics_leave_reset_rows_out():
    stats = RewardStats(2)
    assert np.isnan(stats.array()[:, :2]).all() and (stats.array()[:, 2:] == 0).all()
    reward = np.array([[[3.0], [0.0], [-2.0]], [[0.0], [0.0], [5.0]]], np.float32)  # [M=2, K=3, E=1]
    reset = np.array([[[False], [True], [False]], [[True], [True], [True]]])
    stats.add(reward, reset)
    stats.add(np.full((2, 1, 1), 1.0, np.float32), np.zeros((2, 1, 1), bool))
    np.testing.assert_array_equal(stats.array(), [[-2.0, 3.0, 14.0, 3.0], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(RewardStats(2, stats.array()).array(), stats.array())


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"reward_scale": 0.0}, "reward_scale=0.0 is invalid: must be a finite number in (0.0, inf)"),
        ({"reward_scale": math.nan}, "reward_scale=nan is invalid"),
        ({"reward_clip": -1.0}, "reward_clip=-1.0 is invalid"),
    ],
)
def test_bad_reward_transforms_are_refused_by_name(fields, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        EnvConfig(**fields)
    with pytest.raises(TypeError, match="normalize_reward='yes' must be a bool"):
        EnvConfig(normalize_reward="yes")


def test_the_replay_stores_transformed_rewards_and_the_logs_keep_the_envs(tmp_path):
    """The counting env pays 10 k' + a: stored clip(0.1 r, -2.5, 2.5); logged: the env's return."""
    cfg = counting_config(env=EnvConfig(reward_scale=0.1, reward_clip=2.5), out=str(tmp_path))
    result = train(cfg, progress=False)
    replay = result.state.replay
    reward, flags = np.asarray(replay.reward), np.asarray(replay.flags)
    obs, action = np.asarray(replay.obs)[..., 0], np.asarray(replay.action)
    count = int(np.asarray(replay.count)[0])
    valid = (flags[:, : count - 1] & 4) == 0  # RESET rows hold no transition
    raw = 10 * (obs[:, : count - 1] + 1) + action[:, : count - 1]
    np.testing.assert_allclose(reward[:, : count - 1][valid], np.clip(0.1 * raw, -2.5, 2.5)[valid], rtol=1e-6)
    episodes = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    episodes = [row for row in episodes if "episodic_return" in row]
    assert episodes and all(row["episodic_return"] >= 10 and row["stored_return"] <= 4 * 2.5 for row in episodes)


# --- runs built to fail, healthy runs, and jaxdqn doctor

SHORT = LoopConfig(learning_starts=1_000, train_freq=10, log_every=500, eval_every=5_000, eval_episodes=3)


def short_cartpole(tmp_path, name, total_steps=10_000, num_seeds=2, loop=SHORT, **sections):
    """The cartpole preset, short, with ``sections`` ({field: value} per config section) changed."""
    cfg = with_(**sections)
    return dataclasses.replace(cfg, num_seeds=num_seeds, total_steps=total_steps, loop=loop, out=str(tmp_path / name))


def test_a_diverging_run_flags_itself_and_doctor_reports_it(tmp_path, capsys):
    """Learning rate 0.5 without a target network: the settings flags before compute, then
    divergence or dead units in every seed; ``jaxdqn doctor`` exits 1 with them in order."""
    cfg = short_cartpole(tmp_path, "diverging", optim={"learning_rate": 0.5}, agent={"target_network": False})
    summary = train(cfg, progress=False).summary
    by_seed = {}
    for row in summary["red_flags"]:
        by_seed.setdefault(row.get("seed"), []).append(row["red_flag"])
    assert by_seed[None] == ["no-target-network", "high-learning-rate"]
    assert all({"divergence", "q-collapsed"} & set(by_seed[s]) for s in (0, 1)), by_seed
    rows = [json.loads(line) for line in (tmp_path / "diverging" / "metrics.jsonl").read_text().splitlines()]
    assert [r for r in rows if "red_flag" in r] == [r for r in summary["red_flags"] if "seed" in r]
    capsys.readouterr()
    assert main(["doctor", str(tmp_path / "diverging")]) == 1
    out = capsys.readouterr().out
    headings = [line.split(":")[0] for line in out.splitlines() if line[:1].isdigit()]
    assert headings[:2] == ["1. no-target-network", "2. high-learning-rate"]
    checklist = [flag.name for flag in CHECKLIST]
    listed = [heading.split(". ")[1] for heading in headings]
    assert listed == sorted(listed, key=checklist.index) and len(listed) >= 3
    assert "why:" in out and "try:" in out and "seed 0, step" in out
    assert main(["doctor", str(tmp_path / "diverging"), "--json"]) == 1
    assert json.loads(capsys.readouterr().out) == summary["red_flags"]


def test_a_run_without_target_at_gamma_0999_overestimates(tmp_path):
    """Without a target network, early Q-values overshoot to tens of times the returns (they
    settle later): flagged in some of 4 seeds."""
    cfg = short_cartpole(
        tmp_path,
        "overestimating",
        num_seeds=4,
        replay={"gamma": 0.999},
        optim={"learning_rate": 3e-3},
        agent={"target_network": False},
        loop=dataclasses.replace(SHORT, learning_starts=2_000),
    )
    flags = train(cfg, progress=False).summary["red_flags"]
    assert "overestimation" in names(flags), flags


@pytest.mark.slow
def test_a_run_at_learning_rate_005_collapses(tmp_path):
    """The best evaluation early, then lost: flagged in some of 32 seeds. Which seeds collapse
    depends on the CPU's float sums (3 of 8 on the machine it was built on), so the
    run has enough seeds for one of them to, on any machine."""
    loop = dataclasses.replace(SHORT, log_every=1_000)
    cfg = short_cartpole(
        tmp_path, "collapsing", total_steps=40_000, num_seeds=32, optim={"learning_rate": 0.05}, loop=loop
    )
    assert "collapse" in names(train(cfg, progress=False).summary["red_flags"])


@pytest.mark.slow
def test_a_diverging_run_flags_its_rising_loss(tmp_path):
    cfg = short_cartpole(
        tmp_path,
        "rising",
        total_steps=15_000,
        num_seeds=4,
        optim={"learning_rate": 0.5},
        agent={"target_network": False},
    )
    assert "loss-rising" in names(train(cfg, progress=False).summary["red_flags"])


def test_rewards_scaled_by_1000_trip_the_reward_flag(tmp_path):
    cfg = short_cartpole(tmp_path, "scaled", total_steps=2_000, env={"reward_scale": 1000.0})
    flags = train(cfg, progress=False).summary["red_flags"]
    assert ("large-rewards", 0) in [(r["red_flag"], r.get("seed")) for r in flags]
    assert "root mean square is 1000" in next(r["evidence"] for r in flags if r["red_flag"] == "large-rewards")


def test_a_single_frame_pixel_env_is_flagged_before_compute(tmp_path, capsys):
    cfg = counting_config(env_id="jaxdqn-test/SingleFrame-v0", replay=ReplayConfig(capacity=1000, batch_size=16))
    flags = train(dataclasses.replace(cfg, out=str(tmp_path / "frames")), progress=True).summary["red_flags"]
    assert "single-frame" in names(flags)
    assert "red flag single-frame (step 0): observations (36, 36, 1) uint8 are one frame" in capsys.readouterr().err


@pytest.mark.parametrize("preset", [pytest.param(p, marks=pytest.mark.slow) for p in ("cartpole", "cartpole-fast")])
def test_healthy_presets_raise_no_flag_and_doctor_exits_0(tmp_path, preset, capsys):
    cfg = get_preset(preset)
    if preset == "cartpole":  # the preset, shortened: learning from 2k steps, logs every 1k
        loop = dataclasses.replace(cfg.loop, learning_starts=2_000, log_every=1_000, eval_every=5_000)
        cfg = dataclasses.replace(cfg, total_steps=20_000, num_seeds=2, loop=loop)
    result = train(dataclasses.replace(cfg, out=str(tmp_path / preset)), progress=False)
    assert result.summary["red_flags"] == []
    assert main(["doctor", str(tmp_path / preset)]) == 0
    assert "no red flags." in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize(("preset", "steps"), [("lunarlander", 60_000), ("minatar", 40_000)])
def test_healthy_presets_raise_no_flag_slow(tmp_path, preset, steps):
    pytest.importorskip({"lunarlander": "Box2D", "minatar": "minatar"}[preset], reason=f"{preset} needs its extra")
    cfg = get_preset(preset)
    loop = dataclasses.replace(cfg.loop, log_every=1_000, eval_every=10_000)
    cfg = dataclasses.replace(cfg, total_steps=steps, num_seeds=2, loop=loop, out=str(tmp_path / preset))
    assert train(cfg, progress=False).summary["red_flags"] == []


def test_doctor_refuses_what_is_no_dqn_run(tmp_path, capsys):
    assert main(["doctor", str(tmp_path)]) == 2
    assert "holds no config.json" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"env_id": "FrozenLake-v1", "algo": "q-learning"}))
    assert main(["doctor", str(tmp_path)]) == 2
    assert "is a tabular run" in capsys.readouterr().err


def test_flags_survive_a_resume_bit_for_bit(tmp_path):
    """Stopped at 70 of 300 steps and resumed, a run with a flag before and after the stop and a
    running normaliser writes the same rows as the whole run."""
    cfg = counting_config(
        env=EnvConfig(normalize_reward=True, reward_scale=500.0),
        optim=OptimizerConfig(learning_rate=0.5),
        agent=AgentConfig(target_network=False),
        explore=ExplorationConfig(start_e=1.0, end_e=0.1),
        loop=LoopConfig(learning_starts=32, train_freq=2, log_every=25, eval_every=70, eval_episodes=2),
    )
    whole, resumed = whole_and_resumed(cfg, tmp_path, split=70)
    steps = [row["step"] for row in whole.summary["red_flags"] if "seed" in row]
    assert min(steps) <= 70 < max(steps), whole.summary["red_flags"]
    assert (tmp_path / "halves" / "metrics.jsonl").read_bytes() == (tmp_path / "whole" / "metrics.jsonl").read_bytes()
    assert resumed.summary["red_flags"] == whole.summary["red_flags"]


def test_a_live_flag_is_a_line_above_the_progress_bar():
    import io

    from jaxdqn.host.metrics import ProgressBar

    stream = io.StringIO()
    bar = ProgressBar(1000, 1, stream=stream)
    bar.update(500, [red_flags.flag_row("divergence", 500, "Q reached 1e6", seed=0)])
    bar.close()
    assert "red flag divergence (seed 0, step 500): Q reached 1e6; try: 1. keep a target network" in stream.getvalue()


def test_a_sweep_flags_each_setting_by_its_index(tmp_path):
    from jaxdqn.host.training import sweep

    cfg = counting_config(replay=ReplayConfig(capacity=20_000, batch_size=16), out=str(tmp_path / "sweep"))
    flags = sweep(cfg, [{"learning_rate": 1e-4}, {"learning_rate": 0.01}], progress=False).summary["red_flags"]
    settings = [(row.get("setting"), row["red_flag"]) for row in flags if "seed" not in row]
    assert settings == [(0, "no-exploration-decay"), (1, "high-learning-rate"), (1, "no-exploration-decay")]
