"""The containers the agent and the replay share: the learner's state, a batch and its TD errors.

All are NamedTuples of arrays, so ``jit``, ``vmap``, donation and orbax see plain pytrees. Shapes
are written for one seed; ``jaxdqn.core`` adds a leading seed axis ``S`` to every leaf.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax


class AgentState(NamedTuple):
    """Learner state of one seed.

    Parameters are flax's tree ``{"params": {...}}`` (leaves ``[*shape]`` float32), as
    ``network.init`` makes it, held as a ``jaxdqn.agent.packing.Packed`` (``.unpack()`` gives the
    tree): its small leaves cross each jitted call as one vector.
    """

    params: Any  # Packed flax tree {'params': ...}, online network
    target_params: Any  # the same, target network
    opt_state: Any  # optax state over the Packed parameters
    step: jax.Array  # [] int32, gradient updates done
    key: jax.Array  # [] typed PRNG key of the learner (for agents whose update draws noise)
    hyper: dict  # {"tau", "target_update_period"}: [] float32 each, this member's target update
    learner_hyper: dict  # the learner's own values ({"huber_delta"} for Q-learning), [] float32 each
    noise: Any = None  # [P, D] float32: a noisy network's noise for the next update (``learners.DrawnNoise``)


class Batch(NamedTuple):
    """B transitions with n-step returns already folded in (rlax naming).

    The TD target of row b is ``r_t[b] + discount_t[b] * v(obs_t[b])``.
    """

    obs_tm1: jax.Array  # [B, *obs_shape] observation the action was taken in
    a_tm1: jax.Array  # [B] int32 action
    r_t: jax.Array  # [B] float32 discounted n-step reward sum
    discount_t: jax.Array  # [B] float32 gamma**k, or 0 after a termination
    obs_t: jax.Array  # [B, *obs_shape] observation bootstrapped from
    index: jax.Array  # type: ignore[assignment]  # [B] int32 flat replay row (slot * num_envs + env)
    weight: jax.Array  # [B] float32 loss weight: the importance weight (1 when uniform), 0 for a
    # draw that found no valid row


class TDErrors(NamedTuple):
    """The learner's priorities of the rows of an update's batches (``|td|`` for Q-learning), for
    the priority refresh of the next ``train_step``."""

    index: jax.Array  # type: ignore[assignment]  # [G, B] int32 flat replay rows
    td: jax.Array  # [G, B] float32 the learner's priority of each row
