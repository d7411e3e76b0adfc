"""CartPole's numpy-vectorised env with one random generator per env (host).

gymnasium's ``CartPoleVectorEnv`` steps any number of CartPoles in one numpy call, but draws
every env's reset state from ONE generator, so env ``j``'s episodes depend on how many envs
run beside it. ``SeededCartPoleVectorEnv`` keeps its physics and gives env ``j`` its own
generator, seeded and drawn exactly as ``gym.make("CartPole-v1")`` seeded alone (4 uniforms on
``[-0.05, 0.05)`` per reset): so ``reset(seed=[s_0, s_1, ...])`` makes env ``j`` replay the
episodes of a single CartPole reset with ``s_j`` under the same actions, bit for bit (the
physics is the same float64 arithmetic), whatever the number of envs. ``reset(seed=s)`` seeds
env ``j`` with ``s + j``, as ``SyncVectorEnv`` does.
"""

from __future__ import annotations

import dataclasses
import typing

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv
from gymnasium.utils import seeding


class SeededCartPoleVectorEnv(CartPoleVectorEnv):
    """``CartPoleVectorEnv`` whose env ``j`` draws its reset states from generator ``j``."""

    def __init__(self, num_envs: int = 1, **kwargs):
        super().__init__(num_envs=num_envs, **kwargs)
        self.generators = [seeding.np_random()[0] for _ in range(num_envs)]

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """``seed``: one int (env ``j`` gets ``seed + j``), one per env, or ``None`` (fresh
        entropy for unseeded envs only on the first reset, as ``gym.make`` envs)."""
        if seed is not None:
            seeds = [seed + j for j in range(self.num_envs)] if isinstance(seed, int) else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed={seed!r}: need one seed per env ({self.num_envs}) or a single int.")
            self.generators = [seeding.np_random(s)[0] for s in seeds]
        super().reset(options=options)  # bounds, counters and flags; its shared draw is replaced
        for j in range(self.num_envs):
            self._start(j)
        return self._states().T.astype(np.float32), {}

    def step(self, action):
        """``CartPoleVectorEnv.step``, then the envs it reset (NEXT_STEP) start from their own
        generator's draw."""
        resetting = np.flatnonzero(self.prev_done)
        obs, reward, terminated, truncated, info = super().step(action)
        for j in resetting:
            obs[j] = self._start(int(j))
        return obs, reward, terminated, truncated, info

    def _states(self) -> np.ndarray:
        """``[4, num_envs]`` float64 physics state (set by the first ``reset``)."""
        return typing.cast(np.ndarray, self.state)

    def _start(self, env: int) -> np.ndarray:
        """Start env ``env``'s episode from what ``CartPoleEnv.reset`` draws,
        ``np_random.uniform(low, high, (4,))`` float64, and return that state."""
        start = self.generators[env].uniform(low=self.low, high=self.high, size=(4,))
        self._states()[:, env] = start
        return start


def make(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    """``num_envs`` envs of a CartPole id (its spec's kwargs and time limit) as one
    ``SeededCartPoleVectorEnv``, through ``gym.make_vec`` so the vector env carries the spec."""
    spec = dataclasses.replace(gym.spec(env_id), vector_entry_point=SeededCartPoleVectorEnv)
    return gym.make_vec(spec, num_envs=num_envs, vectorization_mode="vector_entry_point")


def is_cartpole(env_id: str) -> bool:
    """Whether ``env_id`` is one of gymnasium's numpy CartPoles (``CartPole-v0``, ``-v1``)."""
    return env_id in gym.registry and gym.spec(env_id).vector_entry_point == (
        "gymnasium.envs.classic_control.cartpole:CartPoleVectorEnv"
    )
