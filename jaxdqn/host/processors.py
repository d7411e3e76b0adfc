"""Reward processors: the rewards the replay stores, made from the env's one vector step at a time.

A processor has its own state and four methods over ``[S, E]`` arrays:

- ``process(stored, obs, terminated, resetting) -> stored``: this step's rewards as the processors
  before it left them (the env's, for the first), ``obs`` the successor observations and
  ``resetting`` the steps that are NEXT_STEP resets (no transition);
- ``report(stored) -> {key: [S, E]}``: after the whole chain, what it adds this step to the running
  episode sums that episode rows report under ``key`` (``EPISODE_SUMS`` names their ``LoopState``
  field);
- ``restore(host)`` / ``save(host)``: read its state from the loop's ``LoopState`` (a resumed run's,
  or a fresh one) and write it there at a checkpoint.

``jaxdqn.host.rewards.RewardTransform`` (``EnvConfig``'s normalise, scale and clip) and
``jaxdqn.host.counts.StateCounts`` (the count-based bonus) are the two; the loop runs them in that
order, so the bonus is added after the transform. A fork adds a processor to the list that
``jaxdqn.host.training`` builds, and the loop stays as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# an episode row's key -> the LoopState field of its running sum ([S, E] float64)
EPISODE_SUMS = {"intrinsic_return": "episode_intrinsic", "stored_return": "episode_stored"}
NO_SUMS: dict[str, np.ndarray] = {}  # what a run without processors reports (never written to)


class RewardProcessors:
    """The processors of a run, in order, their state restored from ``host`` (a ``LoopState``).
    With none, the stored rewards are the env's own array."""

    def __init__(self, processors: Sequence[Any], host) -> None:
        self.processors = list(processors)
        for processor in self.processors:
            processor.restore(host)

    def __call__(self, reward: np.ndarray, obs, terminated: np.ndarray, resetting: np.ndarray) -> np.ndarray:
        stored = reward
        for processor in self.processors:
            stored = processor.process(stored, obs, terminated, resetting)
        return stored

    def report(self, stored: np.ndarray) -> dict[str, np.ndarray]:
        """The values of this step's episode sums, by their row key."""
        if not self.processors:  # every env step of most runs: no work
            return NO_SUMS
        return {key: value for processor in self.processors for key, value in processor.report(stored).items()}

    def save(self, host) -> None:
        for processor in self.processors:
            processor.save(host)


def start_episode_sum(host, key: str) -> None:
    """Give ``host`` (a ``LoopState``) the running episode sum of ``key`` if it has none (a fresh
    run, or a checkpoint of a run without it)."""
    if getattr(host, EPISODE_SUMS[key]) is None:
        setattr(host, EPISODE_SUMS[key], np.zeros(host.episode_return.shape))
