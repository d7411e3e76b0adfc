"""Count-based exploration (``jaxdqn.host.counts``): SimHash codes, exact counts, the bonus
stored in the replay (hand-checked on the counting env), the intrinsic return logged apart from
the env's, and a resume that continues bit for bit."""

import collections
import dataclasses
import json

import envs_for_tests
import numpy as np
import pytest
from envs_for_tests import counting_config
from flat import flat

from jaxdqn.config import ExplorationConfig, LoopConfig, ReplayConfig
from jaxdqn.host.counts import StateCounts, projections, simhash
from jaxdqn.host.training import train
from jaxdqn.kernels.layout import RESET

envs_for_tests.register()


def test_simhash_sets_bit_j_where_the_jth_projection_is_positive():
    projection = projections(seed=3, seed_index=[0, 1], bits=5, obs_size=3)
    assert projection.shape == (2, 5, 3) and projection.dtype == np.float32
    obs = np.random.default_rng(0).normal(size=(2, 4, 3)).astype(np.float32)
    codes = simhash(obs, projection)
    assert codes.dtype == np.uint64 and codes.shape == (2, 4)
    for m in range(2):
        for e in range(4):
            bits = projection[m] @ obs[m, e] > 0
            assert int(codes[m, e]) == sum(1 << j for j in range(5) if bits[j])
    np.testing.assert_array_equal(projections(3, [1], 5, 3)[0], projection[1])  # by seed index, not position
    assert not np.array_equal(projection[0], projection[1])


def test_sixty_four_bits_fill_one_uint64():
    projection = projections(seed=0, seed_index=[0], bits=64, obs_size=2)
    obs = np.random.default_rng(1).normal(size=(1, 1000, 2)).astype(np.float32)
    codes = simhash(obs, projection)
    top = codes >> np.uint64(63)
    assert set(np.unique(top).tolist()) == {0, 1}  # the 64th bit is used
    np.testing.assert_array_equal(simhash(-obs, projection), ~codes)  # every sign flips (no zero projection)


def test_the_tables_count_exactly_on_a_few_known_states():
    states = np.eye(4, dtype=np.float32)  # 4 directions: 4 distinct codes (checked below)
    counts = StateCounts(projections(0, [0, 1], 64, 4), beta=np.array([1.0, 0.5]))
    assert len(set(simhash(states[None], counts.projection[:1])[0].tolist())) == 4
    rng = np.random.default_rng(0)
    seen = [collections.Counter(), collections.Counter()]
    for _ in range(200):
        which = rng.integers(0, 4, size=(2, 3))
        visits = counts.visit(states[which])
        for m in range(2):
            for e in range(3):
                seen[m][int(which[m, e])] += 1
                assert visits[m, e] == seen[m][int(which[m, e])]  # envs count in order
    assert [sorted(t.values()) for t in counts.tables] == [sorted(c.values()) for c in seen]
    codes, values = counts.to_arrays()
    again = StateCounts(counts.projection, counts.beta)
    again.load(codes, values)
    assert again.tables == counts.tables


def bonus_config(**kwargs):
    return counting_config(
        num_seeds=1,
        num_envs=1,
        total_steps=40,
        explore=ExplorationConfig(start_e=1.0, end_e=1.0, count_beta=0.5),
        loop=LoopConfig(learning_starts=40, train_freq=4, log_every=100, eval_every=0, eval_episodes=2),
        **kwargs,
    )


def test_the_stored_rewards_carry_the_hand_computed_bonus(tmp_path):
    """The counting env's successors are ``[k]``: every ``k >= 1`` shares one SimHash code (the
    signs of the projection's one column) and ``k = 0`` (a reset step's) has the code 0. So the
    bonus of a step is ``0.5 / sqrt(n)``, ``n`` the visits of its successor's code so far, and
    the stored reward is the env's ``10 * k' + a`` plus it; the logged return stays the env's."""
    result = train(dataclasses.replace(bonus_config(), out=str(tmp_path)), progress=False)
    replay = result.state.replay
    count = int(replay.count[0])
    obs, action = np.asarray(replay.obs[0, :count, 0, 0]), np.asarray(replay.action[0, :count, 0])
    reward, flags = np.asarray(replay.reward[0, :count, 0]), np.asarray(replay.flags[0, :count, 0])
    visits, checked = collections.Counter(), 0
    for i in range(count - 1):  # the newest row's successor is not stored yet
        successor_code = obs[i + 1] > 0
        visits[successor_code] += 1
        bonus = 0.5 / np.sqrt(visits[successor_code])
        if flags[i] & RESET:  # a reset step: its successor is counted, its row is no transition
            continue
        np.testing.assert_allclose(reward[i], 10 * obs[i + 1] + action[i] + bonus, rtol=1e-6)
        checked += 1
    assert checked > 20 and visits[False] >= 2  # several episodes
    episodes = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    episodes = [row for row in episodes if "episodic_return" in row]
    assert episodes and all("intrinsic_return" in row for row in episodes)
    first = episodes[0]
    length = first["episodic_length"]
    env_return = sum(10 * k + a for k, a in zip(range(1, length + 1), action[:length], strict=True))
    assert first["episodic_return"] == env_return
    np.testing.assert_allclose(first["intrinsic_return"], sum(0.5 / np.sqrt(n) for n in range(1, length + 1)))


def test_no_bonus_no_counts_and_no_intrinsic_return(tmp_path):
    cfg = dataclasses.replace(bonus_config(), explore=ExplorationConfig(start_e=1.0, end_e=1.0), out=str(tmp_path))
    train(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert not any("intrinsic_return" in row for row in rows)


@pytest.mark.slow
def test_a_run_with_counts_resumes_bit_for_bit(tmp_path):
    """Stopped at 150 of 300 steps and resumed, a count-based run writes the same rows, stores
    the same bonus-carrying rewards and ends with the same parameters as the whole run."""
    cfg = counting_config(
        explore=ExplorationConfig(start_e=1.0, end_e=0.1, count_beta=0.3),
        replay=ReplayConfig(capacity=1000, batch_size=16),
        loop=LoopConfig(learning_starts=32, train_freq=4, log_every=100, eval_every=150, eval_episodes=2),
    )
    whole, resumed = envs_for_tests.whole_and_resumed(cfg, tmp_path, split=150)
    np.testing.assert_array_equal(np.asarray(resumed.state.replay.info), np.asarray(whole.state.replay.info))
    np.testing.assert_array_equal(flat(resumed.state.agent.params), flat(whole.state.agent.params))
    assert (tmp_path / "halves" / "metrics.jsonl").read_bytes() == (tmp_path / "whole" / "metrics.jsonl").read_bytes()
