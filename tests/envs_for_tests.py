"""Tiny gymnasium envs whose correct transitions are known, registered for the tests."""

import dataclasses

import gymnasium as gym
import numpy as np
from gymnasium.utils import EzPickle

from jaxdqn.config import ExplorationConfig, LoopConfig, ReplayConfig, TrainConfig
from jaxdqn.kernels.layout import RESET, TERMINATED, TRUNCATED


class CountingEnv(gym.Env):
    """obs = [k] (steps into the episode); reward = 10 * k' + a after the step to k' = k + 1;
    terminated when a == 1 and k' >= 2; the registration truncates at 4 steps."""

    observation_space = gym.spaces.Box(0.0, 100.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.k += 1
        terminated = bool(action == 1 and self.k >= 2)
        return np.array([self.k], np.float32), float(10 * self.k + action), terminated, False, {}


class EzPickleCountingEnv(CountingEnv, EzPickle):
    """A CountingEnv whose pickle holds its constructor arguments only, as Box2D and Atari envs."""

    def __init__(self):
        EzPickle.__init__(self)


def counting_config(**kwargs) -> TrainConfig:
    """A tiny run on the counting env (2 seeds x 2 envs, 300 steps); ``kwargs`` override."""
    base = dict(
        env_id="jaxdqn-test/Counting-v0",
        num_seeds=2,
        num_envs=2,
        total_steps=300,
        replay=ReplayConfig(capacity=1000, batch_size=16),
        explore=ExplorationConfig(start_e=1.0, end_e=1.0),
        loop=LoopConfig(learning_starts=32, train_freq=4, log_every=100, eval_every=0, eval_episodes=2),
    )
    base.update(kwargs)
    return TrainConfig(**base)


def whole_and_resumed(cfg: TrainConfig, tmp_path, split: int):
    """Train ``cfg`` whole into ``tmp_path/whole``, and into ``tmp_path/halves`` stopped at
    ``split`` steps and resumed to the end; return both results."""
    from jaxdqn.host.training import resume, train

    whole = train(dataclasses.replace(cfg, out=str(tmp_path / "whole")), progress=False)
    halves = dataclasses.replace(cfg, out=str(tmp_path / "halves"), total_steps=split, schedule_steps=cfg.total_steps)
    train(halves, progress=False)
    return whole, resume(tmp_path / "halves", total_steps=cfg.total_steps, progress=False)


def check_counting_rows(replay, capacity: int) -> int:
    """Assert that every stored row of a CountingEnv replay (``[S, C, E, ...]``) is a correct
    transition or a RESET row followed by an episode start; return the transitions checked."""
    count = int(replay.count[0])
    order = [(count - capacity + i) % capacity for i in range(capacity)] if count > capacity else list(range(count))
    num_seeds, _, num_envs = replay.flags.shape
    checked = 0
    for s in range(num_seeds):
        for e in range(num_envs):
            obs = np.asarray(replay.obs[s, order, e, 0])
            action = np.asarray(replay.action[s, order, e])
            reward = np.asarray(replay.reward[s, order, e])
            flags = np.asarray(replay.flags[s, order, e])
            for i in range(len(order) - 1):  # the newest row has no successor yet
                k, a = obs[i], action[i]
                if flags[i] & RESET:
                    # a reset row holds the final observation; the next row starts an episode
                    assert obs[i + 1] == 0.0
                    continue
                assert obs[i + 1] == k + 1, "a transition's successor is the next row"
                assert reward[i] == 10 * (k + 1) + a
                assert bool(flags[i] & TERMINATED) == (a == 1 and k + 1 >= 2)
                assert bool(flags[i] & TRUNCATED) == (k + 1 == 4)  # TimeLimit flags it even on termination
                checked += 1
    return checked


class BrokenEnv(gym.Env):
    """Emits a NaN observation (or reward) at its 5th step."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, broken="obs"):
        self.broken = broken

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        bad = self.t == 5
        obs = np.full(2, np.nan if bad and self.broken == "obs" else 0.0, np.float32)
        return obs, float("nan") if bad and self.broken == "reward" else 0.0, False, False, {}


class SingleFrameEnv(gym.Env):
    """One 36x36 grey frame per observation (its brightness is the step count); reward 1 per
    step, 20 steps an episode: a pixel env without frame stacking."""

    observation_space = gym.spaces.Box(0, 255, (36, 36, 1), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros((36, 36, 1), np.uint8), {}

    def step(self, action):
        self.t += 1
        return np.full((36, 36, 1), 10 * self.t, np.uint8), 1.0, self.t >= 20, False, {}


class MissingDependencyEnv(gym.Env):
    """Stands for an env whose optional package is not installed."""

    def __init__(self):
        raise gym.error.DependencyNotInstalled("fakephysics is not installed")


def register():
    if "jaxdqn-test/Counting-v0" not in gym.registry:
        gym.register("jaxdqn-test/Counting-v0", entry_point=CountingEnv, max_episode_steps=4)
        gym.register("jaxdqn-test/CountingEzPickle-v0", entry_point=EzPickleCountingEnv, max_episode_steps=4)
        gym.register("jaxdqn-test/NanObs-v0", entry_point=BrokenEnv, kwargs={"broken": "obs"})
        gym.register("jaxdqn-test/NanReward-v0", entry_point=BrokenEnv, kwargs={"broken": "reward"})
        gym.register("jaxdqn-test/NeedsExtra-v0", entry_point=MissingDependencyEnv)
        gym.register("jaxdqn-test/SingleFrame-v0", entry_point=SingleFrameEnv)
