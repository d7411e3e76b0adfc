"""The loop's reward processors (``jaxdqn.host.processors``): the stored rewards are the env's
through the chain in order, each processor reports its episode sum, and its state goes through
a ``LoopState`` (a checkpoint) so that a resumed chain goes on as the first would have."""

import numpy as np

from jaxdqn.config import EnvConfig
from jaxdqn.host.counts import StateCounts, projections
from jaxdqn.host.loop import LoopState, finished_episodes
from jaxdqn.host.processors import RewardProcessors
from jaxdqn.host.rewards import RewardTransform

SHAPE = (2, 3)  # members, envs


def fresh_host() -> LoopState:
    return LoopState.begin(np.zeros((*SHAPE, 4), np.float32))


def chain(host: LoopState) -> RewardProcessors:
    transform = RewardTransform(EnvConfig(normalize_reward=True, reward_scale=0.5, reward_clip=3.0), 0.9, SHAPE)
    counts = StateCounts(projections(0, [0, 1], 16, 4), beta=np.array([1.0, 0.25]))
    return RewardProcessors([transform, counts], host)


def steps(count: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        obs = rng.integers(0, 3, size=(*SHAPE, 4)).astype(np.float32)  # few states: repeat visits
        yield rng.normal(size=SHAPE).astype(np.float32) * 4, obs, rng.random(SHAPE) < 0.2


def test_no_processor_stores_the_envs_own_rewards():
    reward = np.ones(SHAPE, np.float32)
    process = RewardProcessors([], fresh_host())
    assert process(reward, None, np.zeros(SHAPE, bool), np.zeros(SHAPE, bool)) is reward
    assert process.report(reward) == {}


def test_the_chain_transforms_then_adds_the_bonus_and_reports_both_sums():
    host = fresh_host()
    process = chain(host)
    transform = RewardTransform(EnvConfig(normalize_reward=True, reward_scale=0.5, reward_clip=3.0), 0.9, SHAPE)
    counts = StateCounts(projections(0, [0, 1], 16, 4), beta=np.array([1.0, 0.25]))
    resetting = np.zeros(SHAPE, bool)
    for reward, obs, terminated in steps(20, 0):
        stored = process(reward, obs, terminated, resetting)
        bonus = counts.bonus(obs)
        np.testing.assert_array_equal(stored, transform(reward, terminated, resetting) + bonus)
        report = process.report(stored)
        assert set(report) == {"stored_return", "intrinsic_return"}
        np.testing.assert_array_equal(report["intrinsic_return"], bonus)
        np.testing.assert_array_equal(report["stored_return"], stored)
    assert host.episode_stored is not None and host.episode_intrinsic is not None  # restore started the sums


def test_episode_rows_carry_the_reported_sums():
    host = LoopState.begin(np.zeros((2, 1, 4), np.float32))  # one env per member: a row per seed
    process = RewardProcessors([RewardTransform(EnvConfig(reward_scale=0.5), 0.9, (2, 1))], host)
    rng = np.random.default_rng(1)
    stored_sum, ended_rows = np.zeros((2, 1)), 0
    for _ in range(60):
        reward, terminated = rng.normal(size=(2, 1)).astype(np.float32), rng.random((2, 1)) < 0.2
        live = ~host.resetting
        stored = process(reward, None, terminated, host.resetting)
        stored_sum = np.where(live, stored_sum + stored, stored_sum)
        rows = finished_episodes(host, reward, terminated, np.zeros((2, 1), bool), 0, process.report(stored))
        for row in rows:
            assert row["stored_return"] == float(stored_sum[row["seed"], 0])
            assert np.isclose(row["stored_return"], 0.5 * row["episodic_return"], atol=1e-5)
        ended_rows += len(rows)
        stored_sum[terminated] = 0.0
    assert ended_rows > 5


def test_a_chain_restored_from_a_saved_loop_state_goes_on_as_the_first():
    host = fresh_host()
    first = chain(host)
    run = list(steps(40, 2))
    resetting = np.zeros(SHAPE, bool)
    for reward, obs, terminated in run[:25]:
        first(reward, obs, terminated, resetting)
    first.save(host)
    saved = LoopState.from_tree(host.to_tree())  # what a checkpoint holds
    second = chain(saved)
    for reward, obs, terminated in run[25:]:
        np.testing.assert_array_equal(
            first(reward, obs, terminated, resetting), second(reward, obs, terminated, resetting)
        )
