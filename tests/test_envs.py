import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from jaxdqn.host.envs import HostEnvs, OneEnv, make_env


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_one_env_steps_as_sync_vector_env_does(env_id):
    one = OneEnv(make_env(env_id))
    sync = gym.vector.SyncVectorEnv([lambda: make_env(env_id)], autoreset_mode=AutoresetMode.NEXT_STEP)
    np.testing.assert_array_equal(one.reset(seed=3)[0], sync.reset(seed=3)[0])
    rng = np.random.default_rng(0)
    episode_ends = 0
    for _ in range(2500):
        actions = rng.integers(0, one.single_action_space.n, size=1).astype(np.int32)
        ours, theirs = one.step(actions)[:4], sync.step(actions)[:4]
        for mine, expected in zip(ours, theirs, strict=True):
            assert mine.dtype == expected.dtype and mine.shape == expected.shape
            np.testing.assert_array_equal(mine, expected)
        episode_ends += int(ours[2][0] or ours[3][0])
    assert episode_ends >= 3  # the NEXT_STEP reset steps were compared too
    assert one.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


def test_a_single_env_is_one_env_and_its_state_resumes_the_stream():
    envs = HostEnvs("CartPole-v1", num_seeds=1, num_envs=1, seed=5)
    assert isinstance(envs.vec, OneEnv)
    envs.reset()
    actions = np.ones((1, 1), np.int32)
    for _ in range(30):  # past an episode end
        envs.step(actions)
    saved = envs.get_state()
    assert saved is not None
    ahead = [envs.step(actions) for _ in range(40)]
    envs.set_state(saved)
    again = [envs.step(actions) for _ in range(40)]
    for first, second in zip(ahead, again, strict=True):
        for a, b in zip(first, second, strict=True):
            np.testing.assert_array_equal(a, b)
    envs.close()


def test_numpy_cartpole_gives_each_env_the_episodes_of_a_cartpole_seeded_alone():
    from jaxdqn.host.vector_cartpole import SeededCartPoleVectorEnv
    from jaxdqn.host.vector_cartpole import make as make_cartpole

    vec = make_cartpole("CartPole-v1", 6)
    assert isinstance(vec, SeededCartPoleVectorEnv) and vec.max_episode_steps == 500
    singles = [lambda: make_env("CartPole-v1") for _ in range(6)]
    sync = gym.vector.SyncVectorEnv(singles, autoreset_mode=AutoresetMode.NEXT_STEP)
    seeds = [11, 3, 8, 100, 4, 5]
    np.testing.assert_array_equal(vec.reset(seed=seeds)[0], sync.reset(seed=seeds)[0])
    rng = np.random.default_rng(1)
    episode_ends = 0
    for _ in range(3000):
        actions = rng.integers(0, 2, size=6)
        ours, theirs = vec.step(actions)[:4], sync.step(actions)[:4]
        for mine, expected in zip(ours, theirs, strict=True):
            np.testing.assert_array_equal(mine, np.asarray(expected, mine.dtype))
        episode_ends += int(ours[2].sum() + ours[3].sum())
    assert episode_ends >= 500  # the resets drew from each env's own generator
    with pytest.raises(ValueError, match=r"seed=\[1, 2\]: need one seed per env \(6\) or a single int"):
        vec.reset(seed=[1, 2])


def test_host_envs_seed_every_env_by_its_place_in_a_plain_run():
    """4+ CartPole envs are one numpy-vectorised env; each env's seed is ``seed + i * E + j``."""
    envs = HostEnvs("CartPole-v1", num_seeds=2, num_envs=3, seed=7, groups=2, first_seed=4)
    assert envs.env_seeds(7) == [7 + 12 + k for k in range(6)] * 2
    obs = envs.reset()
    alone = HostEnvs("CartPole-v1", num_seeds=1, num_envs=1, seed=7 + 4 * 3 + 5)  # seed 5 env 2
    np.testing.assert_array_equal(obs[1, 2], alone.reset()[0, 0])
    np.testing.assert_array_equal(obs[3], obs[1])  # member (group 1, seed 5) is seed 5 of a plain run
    envs.close()
    alone.close()
