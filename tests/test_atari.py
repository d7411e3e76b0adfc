"""Atari through ale-py and gymnasium's wrappers: preprocessing, the atari preset, smoke runs."""

import dataclasses
import json
import sys

import gymnasium as gym
import numpy as np
import pytest

from jaxdqn.agent.networks import NatureCNN
from jaxdqn.builder import network_from
from jaxdqn.host import atari
from jaxdqn.host.envs import HostEnvs, make_env
from jaxdqn.host.training import train
from jaxdqn.presets import get_preset


def wrappers_of(env):
    found = []
    while isinstance(env, gym.Wrapper):
        found.append(env)
        env = env.env
    return found


@pytest.mark.parametrize("training", [True, False])
def test_preprocessed_frames_are_stacked_84x84_uint8_channels_last(training):
    envs = HostEnvs("ALE/Pong-v5", num_seeds=2, num_envs=1, seed=0, training=training)
    try:
        assert envs.obs_shape == (84, 84, 4) and envs.obs_dtype == np.uint8 and envs.frame_stack == 4
        first = envs.reset()
        assert first.shape == (2, 1, 84, 84, 4) and first.dtype == np.uint8
        assert all((first[..., k] == first[..., 0]).all() for k in range(4)), "a new episode repeats its first frame"
        previous = first
        for _ in range(5):
            obs, reward, *_ = envs.step(np.zeros((2, 1), np.int64))
            assert obs.shape == (2, 1, 84, 84, 4) and obs.dtype == np.uint8 and reward.dtype == np.float32
            np.testing.assert_array_equal(obs[..., :3], previous[..., 1:])  # the stack shifts by one frame
            previous = obs
        assert 0 < previous.mean() < 255
    finally:
        envs.close()


def test_training_envs_end_episodes_at_a_life_loss_and_clip_rewards_evaluation_envs_do_not():
    train_env, eval_env = make_env("ALE/Breakout-v5", training=True), make_env("ALE/Breakout-v5", training=False)
    for env in (train_env, eval_env):
        pre = next(w for w in wrappers_of(env) if isinstance(w, gym.wrappers.AtariPreprocessing))
        assert (pre.noop_max, pre.frame_skip, pre.screen_size) == (30, 4, (84, 84))
        assert not pre.terminal_on_life_loss  # it would restart the game: LifeLossEpisodes instead
    assert train_env.unwrapped.get_wrapper_attr("_frameskip") == 1  # AtariPreprocessing skips, not the ALE
    assert any(isinstance(w, atari.LifeLossEpisodes) for w in wrappers_of(train_env))
    assert not any(isinstance(w, atari.LifeLossEpisodes) for w in wrappers_of(eval_env))
    clip = [w for w in wrappers_of(train_env) if isinstance(w, gym.wrappers.TransformReward)]
    assert len(clip) == 1 and not any(isinstance(w, gym.wrappers.TransformReward) for w in wrappers_of(eval_env))
    assert [clip[0].func(r) for r in (7.0, 4.0, 0.0, -3.0)] == [1.0, 1.0, 0.0, -1.0]
    rng = np.random.default_rng(0)

    def play_until_a_life_is_lost(env):
        for _ in range(2000):
            *_, terminated, truncated, _ = env.step(int(rng.integers(4)))
            if terminated or truncated or env.unwrapped.ale.lives() < start_lives:
                return terminated
        raise AssertionError("no life lost in 2000 steps")

    for env, training in ((train_env, True), (eval_env, False)):
        env.reset(seed=0)
        start_lives = env.unwrapped.ale.lives()
        assert play_until_a_life_is_lost(env) == training, "only the training env ends the episode"
        assert env.unwrapped.ale.lives() == start_lives - 1
    obs, _ = train_env.reset()
    assert train_env.unwrapped.ale.lives() == start_lives - 1, "the training reset continues the game"
    assert obs.shape == (84, 84, 4) and all((obs[..., k] == obs[..., 0]).all() for k in range(4))
    for lives in range(start_lives - 1, 0, -1):  # each remaining life is an episode of its own
        for _ in range(2000):
            *_, terminated, truncated, _ = train_env.step(int(rng.integers(4)))
            if terminated or truncated:
                break
        assert terminated and train_env.unwrapped.ale.lives() == lives - 1
        train_env.reset()
    assert train_env.unwrapped.ale.lives() == start_lives, "after the game is over the reset starts a new one"
    for env in (train_env, eval_env):
        env.close()


def test_atari_preset_is_the_nature_recipe():
    preset = get_preset("atari")
    assert preset.env_id == "ALE/Pong-v5" and preset.network.torso == "nature"
    assert (preset.replay.capacity, preset.replay.batch_size, preset.replay.gamma) == (1_000_000, 32, 0.99)
    assert (preset.loop.learning_starts, preset.loop.train_freq) == (50_000, 4)
    assert preset.agent.target_update_period == 10_000  # in updates, as Nature's C
    assert preset.explore.exploration_fraction * preset.schedule_horizon == 1_000_000 and preset.explore.end_e == 0.1
    assert (preset.optim.name, preset.optim.learning_rate, preset.optim.rmsprop_decay) == ("rmsprop", 2.5e-4, 0.95)
    assert preset.loop.eval_epsilon == 0.05 and preset.agent.loss == "huber"
    assert isinstance(network_from(preset, 6, (84, 84, 4)).torso, NatureCNN)


def test_missing_ale_py_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ale_py", None)  # import ale_py now raises ImportError
    with pytest.raises(ValueError, match=r"env_id='ALE/Pong-v5' needs the ale-py package.*\.\[atari\]"):
        atari.register_envs("ALE/Pong-v5")


def pong_config(tmp_path, total_steps, learning_starts):
    preset = get_preset("atari")
    return dataclasses.replace(
        preset,
        total_steps=total_steps,
        out=str(tmp_path),
        replay=dataclasses.replace(preset.replay, capacity=5_000),
        loop=dataclasses.replace(
            preset.loop, learning_starts=learning_starts, log_every=100, eval_every=0, eval_episodes=1
        ),
    )


def check_pong_run(tmp_path, result, updates):
    replay = result.state.replay
    assert replay.obs.shape == (1, 5_000, 1, 84, 84) and replay.obs.dtype == np.uint8  # one frame per row
    assert result.summary["replay_bytes"] == 5_000 * (84 * 84 + 3 * 4) + 4
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert sum(1 for r in rows if "loss" in r) >= 1 and all(np.isfinite(r["loss"]) for r in rows if "loss" in r)
    assert int(result.state.agent.step[0]) == updates
    final = result.summary["final_eval_return"][0]
    assert -21 <= final <= 21 and final == int(final), "a full, unclipped Pong game"


def test_pong_trains_end_to_end_with_frame_efficient_replay(tmp_path):
    result = train(pong_config(tmp_path, total_steps=400, learning_starts=300), progress=False)
    check_pong_run(tmp_path, result, updates=25)


@pytest.mark.slow
def test_pong_smoke_run_of_a_few_thousand_steps(tmp_path):
    result = train(pong_config(tmp_path, total_steps=4_000, learning_starts=2_000), progress=False)
    check_pong_run(tmp_path, result, updates=500)


@pytest.mark.slow
def test_vector_envs_of_any_size_get_the_preprocessing_of_a_single_env():
    """ALE ids register ale-py's own vector env (channels-first stacks, rewards clipped in
    evaluation too): HostEnvs must never use it, for 10 eval envs of 4 seeds as for one env."""
    many = HostEnvs("ALE/Pong-v5", num_seeds=4, num_envs=10, seed=3, training=False)
    try:
        assert isinstance(many.vec, gym.vector.SyncVectorEnv)
        assert many.obs_shape == (84, 84, 4) and many.obs_dtype == np.uint8
        trained_on = make_env("ALE/Pong-v5", training=True).observation_space
        assert many.observation_space == trained_on
        obs = [many.reset()]
        actions = np.random.default_rng(0).integers(0, many.num_actions, (3, 4, 10))
        obs += [many.step(a)[0] for a in actions]
        for seed, env in ((0, 0), (3, 9)):  # env j of seed i is seeded with seed + i * E + j
            one = HostEnvs("ALE/Pong-v5", num_seeds=1, num_envs=1, seed=3 + seed * 10 + env, training=False)
            alone = [one.reset()] + [one.step(a[seed : seed + 1, env : env + 1])[0] for a in actions]
            one.close()
            for together, single in zip(obs, alone, strict=True):
                np.testing.assert_array_equal(together[seed, env], single[0, 0])
    finally:
        many.close()


@pytest.mark.slow
def test_atari_evaluation_with_many_envs_runs_the_nature_cnn(tmp_path):
    """The preset's first evaluation (10 eval envs, 4 seeds) used to die inside the CNN."""
    from jaxdqn.builder import build_core
    from jaxdqn.core import member_keys

    cfg = dataclasses.replace(pong_config(tmp_path, total_steps=400, learning_starts=300), num_seeds=4)
    envs = HostEnvs("ALE/Pong-v5", num_seeds=4, num_envs=10, seed=0, training=False)
    try:
        core = build_core(cfg, envs.num_actions, 4, envs.obs_shape, envs.frame_stack)
        example = np.zeros(envs.obs_shape, envs.obs_dtype)
        state = core.init(member_keys(0, np.arange(4)), example)
        actions = np.asarray(core.greedy_actions(state.agent.params, envs.reset()))
        assert actions.shape == (4, 10) and ((actions >= 0) & (actions < envs.num_actions)).all()
    finally:
        envs.close()


def test_a_run_refuses_eval_envs_that_observe_differently(monkeypatch, tmp_path):
    from jaxdqn.host import envs as envs_module

    real = envs_module.make_vector_env

    def channels_first_eval(env_id, total, training=True, env_cfg=None):
        vec = real(env_id, total, training, env_cfg)
        if not training:
            space = vec.single_observation_space
            vec.single_observation_space = gym.spaces.Box(0, 255, (4, *space.shape[:2]), np.uint8)
        return vec

    monkeypatch.setattr(envs_module, "make_vector_env", channels_first_eval)
    with pytest.raises(ValueError, match=r"env_id='ALE/Pong-v5': the evaluation envs observe Box.*\(4, 84, 84\)"):
        train(pong_config(tmp_path, total_steps=400, learning_starts=300), progress=False)
