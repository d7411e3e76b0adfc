"""The rewards the replay stores: the env's, normalised, scaled and clipped (``EnvConfig``).

``stored = clip(reward_scale * normalize(r), -reward_clip, reward_clip)``, each step optional.
Normalisation is gymnasium's ``NormalizeReward``: each env keeps its discounted return
``G <- gamma * (1 - terminated) * G + r`` and each reward is divided by ``sqrt(var(G) + 1e-8)``,
with no mean subtracted, so a reward's sign is kept. The running variance is kept per seed
(over that seed's envs, with gymnasium's ``update_mean_var_count_from_moments``), so seeds stay
independent; the wrapper itself cannot be used, because one vector env holds every seed's envs
and the numpy CartPole is no list of gymnasium envs. Reset steps (the NEXT_STEP step after an
episode's end) are no env step and change nothing.
"""

from __future__ import annotations

import numpy as np
from gymnasium.wrappers.utils import update_mean_var_count_from_moments

from jaxdqn.config import EnvConfig

NORMALIZE_EPSILON = 1e-8  # gymnasium's NormalizeReward default


class RewardTransform:
    """``EnvConfig``'s transform of ``[M, E]`` rewards; ``state``/``load`` carry the
    normaliser's running statistics through a checkpoint."""

    def __init__(self, cfg: EnvConfig, gamma: float, shape: tuple[int, int]):
        self.scale, self.clip, self.normalize = cfg.reward_scale, cfg.reward_clip, cfg.normalize_reward
        self.gamma = gamma
        self.returns = np.zeros(shape)  # [M, E] the discounted return G of each env
        # [M] the running mean, variance and count of G; count starts at gymnasium's 1e-4
        self.mean, self.var, self.count = np.zeros(shape[0]), np.ones(shape[0]), np.full(shape[0], 1e-4)

    def __call__(self, reward: np.ndarray, terminated: np.ndarray, resetting: np.ndarray) -> np.ndarray:
        """The stored rewards ``[M, E]`` float32 of one vector step (``resetting [M, E]``: the
        step is a reset step, whose reward is 0 and which updates no statistic)."""
        out = reward.astype(np.float64)
        if self.normalize:
            live = ~resetting
            self.returns = np.where(live, self.returns * self.gamma * (1.0 - terminated) + out, self.returns)
            n = live.sum(axis=1)
            batch_mean = np.where(live, self.returns, 0.0).sum(axis=1) / np.maximum(n, 1)
            batch_var = np.where(live, (self.returns - batch_mean[:, None]) ** 2, 0.0).sum(axis=1) / np.maximum(n, 1)
            self.mean, self.var, self.count = update_mean_var_count_from_moments(
                self.mean, self.var, self.count, batch_mean, batch_var, n
            )
            out = out / np.sqrt(self.var + NORMALIZE_EPSILON)[:, None]
        out = out * self.scale
        if self.clip is not None:
            out = np.clip(out, -self.clip, self.clip)
        return out.astype(np.float32)

    def state(self) -> np.ndarray:
        """``[M, E + 3]``: each member's returns, then its mean, variance and count."""
        return np.concatenate([self.returns, self.mean[:, None], self.var[:, None], self.count[:, None]], axis=1)

    def load(self, state: np.ndarray) -> None:
        """Restore what ``state`` returned."""
        self.returns = np.array(state[:, :-3])
        self.mean, self.var, self.count = (np.array(state[:, i]) for i in (-3, -2, -1))


def empty_reward_stats(num_members: int) -> np.ndarray:
    """``[M, 4]``: each member's smallest and largest stored reward (NaN before the first), the
    sum of their squares and their count; what the red-flag checks know of the rewards."""
    stats = np.zeros((num_members, 4))
    stats[:, :2] = np.nan
    return stats


def update_reward_stats(stats: np.ndarray, reward: np.ndarray, reset: np.ndarray) -> np.ndarray:
    """``stats`` with the rewards ``[M, ...]`` of the rows that are no reset row (``reset``,
    same shape) taken in."""
    live = ~reset
    axes = tuple(range(1, reward.ndim))
    low = np.where(live, reward, np.inf).min(axis=axes)
    high = np.where(live, reward, -np.inf).max(axis=axes)
    return np.stack(
        [
            np.fmin(stats[:, 0], np.where(np.isinf(low), np.nan, low)),
            np.fmax(stats[:, 1], np.where(np.isinf(high), np.nan, high)),
            stats[:, 2] + np.where(live, np.square(reward, dtype=np.float64), 0.0).sum(axis=axes),
            stats[:, 3] + live.sum(axis=axes),
        ],
        axis=1,
    )
