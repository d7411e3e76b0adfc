"""Exploration arithmetic: epsilon-greedy, Boltzmann (softmax) and value-noise action selection,
the annealing schedules of their epsilon, temperature and noise scale (optax), and the
importance-exponent schedule of prioritised replay.

Each rule takes its randomness as arrays (uniforms, standard normals) instead of a key: a
per-step program that contains device RNG costs several times more than one without, so
``jaxdqn.core`` draws them in blocks. Each is written
once for an array namespace ``xp``: ``jax.numpy`` inside jitted code, ``numpy`` on the host, with
the same float32 operations in the same order, so both take the same actions
(``jaxdqn.actors`` builds the actors on them).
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


def boltzmann(q, temperature, u, xp=jnp):
    """Softmax (Boltzmann) exploration: action ``a`` w.p. ``pi(a) = exp(q_a / T) / sum_b exp(q_b /
    T)``, sampled by inverse CDF from one uniform per choice.

    Shapes: ``q [..., N, A]``, ``temperature`` broadcastable to ``[..., N]`` (``T >= 0``),
    ``u [..., N]`` uniforms in [0, 1) ``-> [..., N] int32``: the first ``a`` whose cumulative
    weight exceeds ``u * sum_b w_b``, with ``w = exp((q - max_a q) / T)``. Subtracting the max
    keeps every weight in (0, 1], so no temperature overflows; ``T = 0`` (and any ``T`` small
    enough that the other weights underflow) is greedy, uniform among tied maxima. numpy and XLA
    may round ``exp`` differently in the last bit, so the two forms can differ only where ``u``
    lies within a rounding error of a CDF boundary.
    """
    cumulative = xp.cumsum(boltzmann_weights(q, temperature, xp), axis=-1)
    below = cumulative < u[..., None] * cumulative[..., -1:]
    return xp.minimum(below.sum(axis=-1), q.shape[-1] - 1).astype(xp.int32)


def boltzmann_weights(q, temperature, xp=jnp):
    """``[..., A]`` the unnormalised Boltzmann probabilities ``exp((q - max_a q) / T)`` of ``q
    [..., A]`` at ``temperature`` (broadcastable to ``q.shape[:-1]``); at ``T = 0`` 1 on the
    maxima and 0 elsewhere. An action of value ``-inf`` gets weight 0 (a masked action)."""
    temperature = xp.asarray(temperature, xp.float32)[..., None]
    top = q.max(axis=-1, keepdims=True)
    positive = temperature > 0
    scaled = (q - top) / xp.where(positive, temperature, xp.float32(1))
    scaled = xp.where(positive, scaled, xp.where(q == top, xp.float32(0), xp.float32(-xp.inf)))
    return xp.exp(scaled)


def value_noise(q, eta, z, xp=jnp):
    """Value-noise exploration: ``argmax_a (q_a + eta * z_a)``, Gaussian noise of scale ``eta``
    on every action's value (``eta = 0`` is greedy).

    Shapes: ``q [..., N, A]``, ``eta`` broadcastable to ``[..., N]``, ``z [..., N, A]`` standard
    normals ``-> [..., N] int32``.
    """
    eta = xp.asarray(eta, xp.float32)[..., None]
    return greedy_actions(q + eta * z, xp)


def beta_schedule(total_steps: int):
    """Importance exponent of prioritised replay: ``beta(step, beta0)`` runs ``beta0 -> 1``
    linearly over ``total_steps`` env steps, then stays 1 (Schaul et al. 2016)."""

    def beta(step, beta0):
        return optax.linear_schedule(beta0, 1.0, max(1, total_steps))(step)

    return beta


def anneal_schedule(kind: str, total_steps: int):
    """``value(step, start, end, fraction)``: ``start -> end`` over ``T = max(1, floor(fraction *
    total_steps))`` steps, then constant; the schedule of epsilon, of the Boltzmann temperature
    and of the value-noise scale alike.

    ``linear``: ``start + (end - start) * min(t / T, 1)``; ``exponential``: ``start * (end /
    start) ** min(t / T, 1)``, the same line in log space. Both are ``optax.linear_schedule`` on
    the progress ``t / T``, so the values may be traced (one member's hyperparameters,
    ``TrainState.actor_hyper``).
    """
    if kind not in ("linear", "exponential"):
        raise ValueError(f"schedule={kind!r} is invalid: choose 'linear' or 'exponential'.")

    def value(step, start, end, fraction):
        progress = step / jnp.maximum(1.0, jnp.floor(fraction * total_steps))
        if kind == "linear":
            return optax.linear_schedule(start, end, 1)(progress)
        return jnp.exp(optax.linear_schedule(jnp.log(start), jnp.log(end), 1)(progress))

    return value
