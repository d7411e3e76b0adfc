"""Small MDPs jaxdqn registers under the ``jaxdqn/`` namespace (``check_env_id`` does it when a
run names one): toy-text variants gymnasium offers only through keyword arguments, and Sutton
and Barto's maximization-bias MDP (Example 6.7, Figure 6.5).

- ``jaxdqn/FrozenLakeDeterministic-v1``, ``jaxdqn/FrozenLake8x8Deterministic-v1``: FrozenLake
  4x4 and 8x8 with ``is_slippery=False`` (every move goes where it points), time limits 100 and
  200 as gymnasium's.
- ``jaxdqn/MaximizationBias-v0``: ``MaximizationBias``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

NAMESPACE = "jaxdqn/"


class MaximizationBias(gym.Env):
    """Sutton and Barto (2018), Example 6.7: from state A (0), ``left`` (action 0) leads to B (1)
    with reward 0 and ``right`` (action 1) ends the episode with reward 0; from B every one of
    the ``num_b_actions`` actions ends it with a reward drawn from ``N(-0.1, 1)``. Going left is
    worse in expectation (-0.1), yet the max over B's noisy estimates makes Q-learning prefer it
    early on. The end state is 2. A allows two actions only: ``valid_actions [3, A]`` says so
    (``jaxdqn.tabular`` masks the others), and an invalid action at A is refused."""

    def __init__(self, num_b_actions: int = 10):
        self.metadata = {"render_modes": []}
        self.observation_space = gym.spaces.Discrete(3)
        self.action_space = gym.spaces.Discrete(num_b_actions)
        self.valid_actions = np.ones((3, num_b_actions), bool)
        self.valid_actions[0, 2:] = False
        self.state = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0
        return 0, {}

    def step(self, action):
        action = int(action)
        if self.state == 0:
            if not self.valid_actions[0, action]:
                raise ValueError(f"action={action} is invalid in state A: choose 0 (left) or 1 (right).")
            self.state = 1 if action == 0 else 2
            return self.state, 0.0, self.state == 2, False, {}
        self.state = 2
        return 2, float(self.np_random.normal(-0.1, 1.0)), True, False, {}


def register() -> None:
    """Register the ``jaxdqn/`` envs (once)."""
    if f"{NAMESPACE}MaximizationBias-v0" in gym.registry:
        return
    gym.register(f"{NAMESPACE}MaximizationBias-v0", entry_point="jaxdqn.host.toy_envs:MaximizationBias")
    lake = "gymnasium.envs.toy_text.frozen_lake:FrozenLakeEnv"
    gym.register(f"{NAMESPACE}FrozenLakeDeterministic-v1", lake, max_episode_steps=100, kwargs={"is_slippery": False})
    gym.register(
        f"{NAMESPACE}FrozenLake8x8Deterministic-v1",
        lake,
        max_episode_steps=200,
        kwargs={"map_name": "8x8", "is_slippery": False},
    )
