"""Count-based exploration (Tang et al. 2017, "#Exploration"): visit counts of SimHash codes of
the observations, per member, and the bonus ``beta / sqrt(n(phi(s')))`` they give.

``phi(s) = sign(A g(s))``: ``g`` flattens an observation to ``[D]`` float32, ``A`` is a fixed
``[k, D]`` standard-normal matrix per member (drawn from the run seed and the member's seed
index, so seed ``i`` gets the same one in a plain run, in a sweep and after a resume), and the
``k <= 64`` signs pack into one uint64 code (bit ``j`` set where ``(A g(s))_j > 0``).

The counts are exact: one dict per member from code to visits, not a count-min sketch, so no
two codes ever share a count. A dict costs memory per distinct code only (a SimHash of ``k``
hyperplanes through the origin of a ``D``-dimensional space has ``O(k**(D-1))`` cells, so few
on low-dimensional states) and one lookup per env step, which is cheap beside the env step.
The tables live on the host with the loop's other per-episode state (``jaxdqn.host.loop``) and
go into its checkpoints as arrays (``to_arrays`` / ``from_arrays``), so a resumed run continues
bit for bit.
"""

from __future__ import annotations

import numpy as np

from jaxdqn.host.processors import start_episode_sum

# mixed into the SeedSequence of a member's projection, so it is independent of the run's other
# host-side streams drawn from the same seed
PROJECTION_STREAM = 0x51A5


def projections(seed: int, seed_index, bits: int, obs_size: int) -> np.ndarray:
    """``[M, bits, obs_size]`` float32: the SimHash matrix ``A`` of each member, from the run
    ``seed`` and the members' seed indices ``seed_index [M]``."""
    return np.stack(
        [
            np.random.default_rng([seed, int(i), PROJECTION_STREAM]).standard_normal((bits, obs_size), np.float32)
            for i in seed_index
        ]
    )


def simhash(obs, projection) -> np.ndarray:
    """``[M, E]`` uint64 codes ``phi(s) = sign(A g(s))`` of observations ``obs [M, E, ...]`` under
    ``projection [M, k, D]`` (``D`` the observation's size; bit ``j`` is ``(A g(s))_j > 0``)."""
    members, envs = obs.shape[:2]
    flat = np.asarray(obs, np.float32).reshape(members, envs, -1)
    bits = np.einsum("med,mkd->mek", flat, projection) > 0
    packed = np.packbits(bits, axis=-1, bitorder="little")  # [M, E, ceil(k / 8)] uint8
    padded = np.zeros((members, envs, 8), np.uint8)
    padded[..., : packed.shape[-1]] = packed
    return padded.view("<u8")[..., 0]


class StateCounts:
    """Visit counts of the members' SimHash codes and the bonus they give.

    ``projection [M, k, D]`` float32 (``projections``), ``beta [M]`` the bonus scale of each
    member (a sweep may vary it; 0 gives no bonus, though its member's states are counted).
    """

    def __init__(self, projection: np.ndarray, beta: np.ndarray):
        self.projection = projection
        self.beta = np.asarray(beta, np.float32)
        self.tables: list[dict[int, int]] = [{} for _ in range(projection.shape[0])]
        self.last_bonus = np.zeros(0, np.float32)  # [M, E] the latest step's bonus (``process``)

    def visit(self, obs) -> np.ndarray:
        """Count one visit of each observation of ``obs [M, E, ...]`` and return ``n(phi(s))``
        ``[M, E]`` int64 after it; within a member, envs count in order (an env that meets the
        code another env just visited sees that visit too)."""
        codes = simhash(obs, self.projection).tolist()
        visits = np.empty((len(codes), len(codes[0])), np.int64)
        for m, (table, row) in enumerate(zip(self.tables, codes, strict=True)):
            for e, code in enumerate(row):
                count = table.get(code, 0) + 1
                table[code] = count
                visits[m, e] = count
        return visits

    def bonus(self, obs) -> np.ndarray:
        """``[M, E]`` float32 ``beta / sqrt(n(phi(s')))`` for successors ``obs [M, E, ...]``,
        counting their visit first (so a state never seen before gets ``beta``)."""
        return self.beta[:, None] / np.sqrt(self.visit(obs)).astype(np.float32)

    def process(self, stored: np.ndarray, obs, terminated: np.ndarray, resetting: np.ndarray) -> np.ndarray:
        """A reward processor's step (``jaxdqn.host.processors``): the bonus of the successors
        added to the stored rewards (the env's returns stay the env's)."""
        self.last_bonus = self.bonus(obs)
        return stored + self.last_bonus

    def report(self, stored: np.ndarray) -> dict[str, np.ndarray]:
        """Episode rows report the bonus's return (``intrinsic_return``)."""
        return {"intrinsic_return": self.last_bonus}

    def restore(self, host) -> None:
        """The visit tables from ``host`` (a ``LoopState``), if it holds them."""
        if host.count_codes is not None and host.count_visits is not None:
            self.load(host.count_codes, host.count_visits)
        start_episode_sum(host, "intrinsic_return")

    def save(self, host) -> None:
        host.count_codes, host.count_visits = self.to_arrays()

    def to_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(codes [M, N] uint64, visits [M, N] int64)``, each member's table padded with
        zero visits to the longest (``N >= 1``), for a checkpoint."""
        width = max(1, *(len(table) for table in self.tables))
        codes, visits = np.zeros((len(self.tables), width), np.uint64), np.zeros((len(self.tables), width), np.int64)
        for m, table in enumerate(self.tables):
            codes[m, : len(table)] = list(table.keys())
            visits[m, : len(table)] = list(table.values())
        return codes, visits

    def load(self, codes: np.ndarray, visits: np.ndarray) -> None:
        """Restore the tables ``to_arrays`` saved (entries of zero visits are padding)."""
        self.tables = [
            {int(c): int(v) for c, v in zip(member_codes, member_visits, strict=True) if v > 0}
            for member_codes, member_visits in zip(codes, visits, strict=True)
        ]
