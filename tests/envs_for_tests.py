"""Tiny gymnasium envs whose correct transitions are known, registered for the tests."""

import gymnasium as gym
import numpy as np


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


class MissingDependencyEnv(gym.Env):
    """Stands for an env whose optional package is not installed."""

    def __init__(self):
        raise gym.error.DependencyNotInstalled("fakephysics is not installed")


def register():
    if "jaxdqn-test/Counting-v0" not in gym.registry:
        gym.register("jaxdqn-test/Counting-v0", entry_point=CountingEnv, max_episode_steps=4)
        gym.register("jaxdqn-test/NanObs-v0", entry_point=BrokenEnv, kwargs={"broken": "obs"})
        gym.register("jaxdqn-test/NanReward-v0", entry_point=BrokenEnv, kwargs={"broken": "reward"})
        gym.register("jaxdqn-test/NeedsExtra-v0", entry_point=MissingDependencyEnv)
