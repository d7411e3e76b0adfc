"""Exploration: epsilon-greedy action selection and epsilon schedules (optax), and the
importance-exponent schedule of prioritised replay.

Epsilon-greedy takes its randomness as two uniforms per state instead of a key: a per-step
program that contains device RNG costs several times more than one without, so ``jaxdqn.core``
draws these uniforms in blocks and ``Agent.act`` draws them from its key.
"""

from __future__ import annotations

import jax.numpy as jnp
import optax


def epsilon_greedy(q, epsilon, u_explore, u_action, xp=jnp):
    """Greedy action w.p. ``1 - epsilon``, else uniform over the A actions.

    Shapes: ``q [..., N, A]``, ``epsilon`` broadcastable to ``[..., N]``, ``u_explore [..., N]``,
    ``u_action [..., N]`` (uniforms in [0, 1)) ``-> [..., N] int32``. The random action is
    ``floor(u_action * A)``. ``xp`` is the array namespace: ``jax.numpy`` inside jitted code,
    ``numpy`` for the host's acting path (the same float32 arithmetic, so the same actions).
    """
    return xp.where(u_explore < epsilon, random_actions(u_action, q.shape[-1], xp), greedy_actions(q, xp))


def greedy_actions(q, xp=jnp):
    """``argmax_a q [..., A] -> [...]`` int32 (the first of tied actions): what
    ``epsilon_greedy`` picks where it does not explore."""
    return q.argmax(axis=-1).astype(xp.int32)  # the method: numpy's np.argmax wrapper adds Python overhead


def random_actions(u_action, num_actions: int, xp=jnp):
    """The uniform action ``floor(u_action * A)`` (capped at ``A - 1``), int32, of the shape
    of ``u_action``: what ``epsilon_greedy`` picks where it explores."""
    return xp.minimum((u_action * num_actions).astype(xp.int32), num_actions - 1)


def beta_schedule(total_steps: int):
    """Importance exponent of prioritised replay: ``beta(step, beta0)`` runs ``beta0 -> 1``
    linearly over ``total_steps`` env steps, then stays 1 (Schaul et al. 2016)."""

    def beta(step, beta0):
        return optax.linear_schedule(beta0, 1.0, max(1, total_steps))(step)

    return beta


def epsilon_schedule(kind: str, total_steps: int):
    """``epsilon(step, start_e, end_e, exploration_fraction)``: ``start_e -> end_e`` over
    ``T = max(1, floor(exploration_fraction * total_steps))`` steps, then constant.

    ``linear``: ``start_e + (end_e - start_e) * min(t / T, 1)``; ``exponential``:
    ``start_e * (end_e / start_e) ** min(t / T, 1)``, the same line in log space. Both are
    ``optax.linear_schedule`` on the progress ``t / T``, so the values may be traced (one
    member's hyperparameters, see ``jaxdqn.types.Hyper``).
    """
    if kind not in ("linear", "exponential"):
        raise ValueError(f"schedule={kind!r} is invalid: choose 'linear' or 'exponential'.")

    def epsilon(step, start_e, end_e, exploration_fraction):
        progress = step / jnp.maximum(1.0, jnp.floor(exploration_fraction * total_steps))
        if kind == "linear":
            return optax.linear_schedule(start_e, end_e, 1)(progress)
        return jnp.exp(optax.linear_schedule(jnp.log(start_e), jnp.log(end_e), 1)(progress))

    return epsilon
