"""Unbatched TD kernels and losses in rlax's conventions.

Each kernel handles ONE transition (``q_tm1: [A]``, ``a_tm1: []``, ``r_t: []``,
``discount_t: []``, ``q_t: [A]``) and is batched with ``jax.vmap``. Bootstrap targets are wrapped
in ``stop_gradient``. ``discount_t`` already holds ``gamma * (1 - terminated)`` (or ``gamma**k``
for an n-step return), so termination is a zero discount, never a ``done`` flag.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def q_learning(q_tm1, a_tm1, r_t, discount_t, q_t):
    """Q-learning TD error (Watkins 1989).

    ``td = r_t + discount_t * max_a q_t[a] - q_tm1[a_tm1]``.

    Shapes: ``q_tm1 [A], a_tm1 [], r_t [], discount_t [], q_t [A] -> td []``.
    """
    target = r_t + discount_t * jnp.max(q_t)
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def double_q_learning(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector):
    """Double Q-learning TD error (van Hasselt et al. 2016).

    ``td = r_t + discount_t * q_t_value[argmax_a q_t_selector[a]] - q_tm1[a_tm1]``: the online
    network (``q_t_selector``) picks the action, the target network (``q_t_value``) values it.
    With ``q_t_selector == q_t_value`` this equals ``q_learning``.

    Shapes: ``q_tm1 [A], a_tm1 [], r_t [], discount_t [], q_t_value [A], q_t_selector [A]``.
    """
    best = jnp.argmax(q_t_selector)
    target = r_t + discount_t * q_t_value[best]
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def n_step_return(r_t, discount_t):
    """Fold n rewards into one reward and one bootstrap discount.

    ``G = sum_j (prod_{k<j} discount_t[k]) * r_t[j]`` and ``Gamma = prod_j discount_t[j]``, so the
    n-step target is ``G + Gamma * v``. Steps past the end of a window are given ``r = 0`` and
    ``discount = 1`` by the caller; a termination is ``discount = 0``.

    Shapes: ``r_t [n], discount_t [n] -> (G [], Gamma [])``.
    """
    discount_before = jnp.cumprod(jnp.concatenate([jnp.ones((1,), discount_t.dtype), discount_t[:-1]]))
    return jnp.sum(discount_before * r_t), jnp.prod(discount_t)


def n_step_target(r_t, discount_t, v_t):
    """n-step bootstrapped target ``G + Gamma * v_t`` (Sutton & Barto 2018, sec. 7.1).

    E.g. ``r = (1, 0, 0)``, ``discount = (0.99,) * 3``, ``v = 100`` gives ``1 + 0.99**3 * 100``.

    Shapes: ``r_t [n], discount_t [n], v_t [] -> []``.
    """
    ret, discount = n_step_return(r_t, discount_t)
    return ret + discount * v_t


def l2_loss(x):
    """``0.5 * x**2`` (elementwise)."""
    return 0.5 * jnp.square(x)


def huber_loss(x, delta: float = 1.0):
    """Huber loss: ``0.5 x**2`` for ``|x| <= delta``, else ``delta * (|x| - 0.5 delta)``."""
    abs_x = jnp.abs(x)
    quadratic = jnp.minimum(abs_x, delta)
    return 0.5 * jnp.square(quadratic) + delta * (abs_x - quadratic)
