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
from jaxdqn.host.processors import start_episode_sum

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

    def process(self, stored: np.ndarray, obs, terminated: np.ndarray, resetting: np.ndarray) -> np.ndarray:
        """A reward processor's step (``jaxdqn.host.processors``): the transformed rewards."""
        return self(stored, terminated, resetting)

    def report(self, stored: np.ndarray) -> dict[str, np.ndarray]:
        """Episode rows report the return the replay stored (``stored_return``)."""
        return {"stored_return": stored}

    def restore(self, host) -> None:
        """The normaliser's statistics from ``host`` (a ``LoopState``), if it holds them."""
        if host.reward_normalizer is not None:
            self.load(host.reward_normalizer)
        start_episode_sum(host, "stored_return")

    def save(self, host) -> None:
        host.reward_normalizer = self.state()

    def state(self) -> np.ndarray:
        """``[M, E + 3]``: each member's returns, then its mean, variance and count."""
        return np.concatenate([self.returns, self.mean[:, None], self.var[:, None], self.count[:, None]], axis=1)

    def load(self, state: np.ndarray) -> None:
        """Restore what ``state`` returned."""
        self.returns = np.array(state[:, :-3])
        self.mean, self.var, self.count = (np.array(state[:, i]) for i in (-3, -2, -1))


class RewardStats:
    """Each member's smallest and largest stored reward (NaN before the first), the sum of their
    squares and their count: what the red-flag checks know of the rewards, ``[M, 4]``.

    ``add`` keeps a copy of each write's rewards and ``array`` reduces them when asked (at a log
    or a checkpoint), so a write costs two small copies rather than the reductions."""

    def __init__(self, num_members: int, saved: np.ndarray | None = None):
        if saved is None:
            saved = np.zeros((num_members, 4))
            saved[:, :2] = np.nan
        self.stats = np.array(saved, np.float64)
        self.pending: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, reward: np.ndarray, reset: np.ndarray) -> None:
        """The rewards ``[M, K, E]`` of written rows; those of reset rows (``reset [M, K, E]``:
        reward 0, never a transition) do not count."""
        self.pending.append((reward.copy(), reset.copy()))

    def array(self) -> np.ndarray:
        """``[M, 4]``: the statistics of every reward added so far (a copy)."""
        if self.pending:
            rewards, resets = zip(*self.pending, strict=True)
            reward, reset = np.concatenate(rewards, axis=1), np.concatenate(resets, axis=1)
            self.pending.clear()
            flat, live = reward.reshape(len(reward), -1), ~reset.reshape(len(reset), -1)
            low = np.where(live, flat, np.inf).min(axis=1)
            high = np.where(live, flat, -np.inf).max(axis=1)
            low[np.isinf(low)], high[np.isinf(high)] = np.nan, np.nan  # +-inf: no reward yet
            squares = np.where(live, flat, 0.0).astype(np.float64) ** 2
            np.fmin(self.stats[:, 0], low, out=self.stats[:, 0])
            np.fmax(self.stats[:, 1], high, out=self.stats[:, 1])
            self.stats[:, 2] += squares.sum(axis=1)
            self.stats[:, 3] += live.sum(axis=1)
        return self.stats.copy()
