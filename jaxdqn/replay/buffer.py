"""The replay buffer as a bundle of pure functions: ``make_replay(...) -> Replay``.

``make_replay`` validates its arguments into a ``ReplaySpec`` and binds it, with
``functools.partial``, to the module-level functions that do the work, each replaceable and
testable on its own:

- ``jaxdqn.replay.ring``: the preallocated ring of rows (one per env per step, ``[C, E, ...]`` per
  seed; each observation stored once, frames once each), its writes and its row queries;
- ``jaxdqn.replay.samplers``: n-step transitions assembled at sample time, and the registered
  samplers (``uniform``, ``prioritized``) that pick their rows;
- ``jaxdqn.replay.priorities``: the sum tree of a prioritised replay, kept in step with the ring
  (``sync``) and with the learner's priorities (``update_priorities``).

The whole state is a ``ReplayState`` pytree that ``jit``, ``vmap``, donation and orbax handle.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import NamedTuple

from jaxdqn.kernels.layout import RESET, TERMINATED, TRUNCATED
from jaxdqn.replay import priorities, ring
from jaxdqn.replay.ring import ReplaySpec, pack_info
from jaxdqn.replay.samplers import CANDIDATES, SAMPLERS

__all__ = ["CANDIDATES", "RESET", "TERMINATED", "TRUNCATED", "Replay", "ReplaySpec", "make_replay", "pack_info"]


class Replay(NamedTuple):
    """Pure functions of one seed's replay buffer.

    - ``init(example_obs [*obs_shape]) -> ReplayState`` (with ``frame_stack=K > 1`` the storage
      holds one frame per row, ``[C, E, *obs_shape[:-1]]``)
    - ``extend(state, rows: Rows [F, E, ...], num_rows) -> state``: write the first ``num_rows``
      staged steps (one program for every count)
    - ``add(state, obs [E, ...], action [E], reward [E], terminated [E], truncated [E], reset [E])``:
      one step
    - ``mark_newest_reset(state) -> state``: the newest row of each env becomes a RESET row
    - ``sample(state, key, batch_size, beta=1.0, gamma=None) -> Batch`` (``batch_size`` is
      static; ``beta`` is the importance exponent of prioritised sampling; ``gamma`` may be
      traced, default: the spec's)
    - ``sync(state, whole=None) -> state``: prioritised only (else ``None``); gives the rows
      added since the last sync their priorities (prioritised sampling sees the rows as of the
      last sync); ``sync_fits(state) -> [] bool`` whether ``whole=False`` suffices
    - ``update_priorities(state, index [K], td [K], alpha=None) -> state`` (prioritised only,
      else ``None``)
    - ``valid_mask(state) -> [C, E] bool`` rows that can start a transition
    - ``prioritized``: whether sampling follows the priorities; ``spec``: the ``ReplaySpec``
    - ``hyperparameters``: name -> built value of what a member may set on its own (a sweep):
      the discount ``gamma`` of the n-step returns and, prioritised, ``alpha`` and ``beta0`` (the
      importance exponent's start); ``TrainState.replay_hyper`` holds each member's, and the
      step cycle passes them to ``sample`` and ``update_priorities``
    """

    init: Callable
    extend: Callable
    add: Callable
    mark_newest_reset: Callable
    sample: Callable
    sync: Callable | None
    sync_fits: Callable | None
    update_priorities: Callable | None
    valid_mask: Callable
    prioritized: bool
    spec: ReplaySpec
    hyperparameters: Mapping[str, float]


def sample(spec: ReplaySpec, state, key, batch_size: int, beta=1.0, gamma=None):
    """``batch_size`` transitions from the spec's sampler (``jaxdqn.replay.samplers.SAMPLERS``)."""
    gamma = spec.gamma if gamma is None else gamma
    return SAMPLERS[spec.sampler].sample(spec, state, key, batch_size, beta, gamma)


def make_replay(
    *,
    capacity: int,
    num_envs: int,
    n_step: int = 1,
    gamma: float = 0.99,
    prioritized: bool = False,
    mode: str | None = None,
    alpha: float = 0.6,
    beta0: float = 0.4,
    priority_eps: float = 1e-6,
    sync_every: int = 1,
    frame_stack: int = 1,
    kernels: bool = True,
) -> Replay:
    """Ring buffer of ``capacity`` rows for each of ``num_envs`` envs, n-step at sample time,
        sampled in ``mode`` (a sampler's name in ``jaxdqn.replay.samplers.SAMPLERS``: ``"uniform"``,
        ``"prioritized"``, ``"latest"``; default ``"prioritized"`` with ``prioritized``, else
        ``"uniform"``); a prioritised sampler reads priorities ``(|td| + priority_eps)**alpha`` and
    weighs its rows by an importance exponent annealed from ``beta0`` (``policy.beta_schedule``).

        ``sync_every``: the rows per env usually added between two ``sync`` calls (the training
        period in vector steps); longer gaps are handled exactly, by a slower path.
        ``frame_stack``: ``K > 1`` for observations ``[..., K]`` that stack the last ``K`` frames on
        their last axis; each row then stores its newest frame only (``jaxdqn.replay.ring``).
        ``kernels``: on CPU, run the assembly of sampled transitions and the priority update as one
        kernel call each (``jaxdqn.kernels.replay``); ``False`` runs the jnp programs every other
        platform runs.
    """
    if n_step >= capacity:
        raise ValueError(f"n_step={n_step} must be smaller than capacity={capacity}.")
    if not isinstance(frame_stack, int) or isinstance(frame_stack, bool) or not 1 <= frame_stack < capacity:
        raise ValueError(f"frame_stack={frame_stack!r} must be an int in [1, capacity={capacity}).")
    name = mode if mode is not None else ("prioritized" if prioritized else "uniform")
    SAMPLERS.lookup(name)  # an unknown name is refused here, naming the registered ones
    if mode is not None and prioritized and not SAMPLERS[name].prioritized:
        raise ValueError(
            f"mode={name!r} is invalid: it does not read priorities, so it cannot be combined with prioritized=True "
            "(drop --replay.prioritized, or use mode='prioritized')."
        )
    spec = ReplaySpec(
        capacity=capacity,
        num_envs=num_envs,
        n_step=n_step,
        gamma=gamma,
        sampler=name,
        prioritized=SAMPLERS[name].prioritized,
        alpha=alpha,
        priority_eps=priority_eps,
        sync_every=sync_every,
        frame_stack=frame_stack,
        kernels=kernels,
    )
    bind = functools.partial
    return Replay(
        init=bind(ring.init, spec),
        extend=bind(ring.extend, spec),
        add=bind(ring.add, spec),
        mark_newest_reset=bind(ring.mark_newest_reset, spec),
        sample=bind(sample, spec),
        sync=bind(priorities.sync, spec) if spec.prioritized else None,
        sync_fits=bind(priorities.sync_fits, spec) if spec.prioritized else None,
        update_priorities=bind(priorities.update_priorities, spec) if spec.prioritized else None,
        valid_mask=bind(ring.valid_mask, spec),
        prioritized=spec.prioritized,
        spec=spec,
        hyperparameters=MappingProxyType(
            {"gamma": gamma, **({"alpha": alpha, "beta0": beta0} if spec.prioritized else {})}
        ),
    )
