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


def categorical_l2_project(z_p, probs, z_q):
    """Project the distribution ``probs`` on atoms ``z_p`` onto the support ``z_q`` (Bellemare et
    al. 2017, Algorithm 1; rlax's argument order).

    Each atom's mass is split between the two atoms of ``z_q`` around it, in proportion to
    closeness: an atom at ``z`` with ``z_q[j] <= z <= z_q[j+1]`` gives ``(z_q[j+1] - z) / (z_q[j+1]
    - z_q[j])`` of its mass to ``z_q[j]`` and the rest to ``z_q[j+1]``. Atoms outside ``[z_q[0],
    z_q[-1]]`` are clipped onto the edge atoms first. So mass is conserved and a projection onto
    its own support is the identity. ``z_q`` must be increasing; it may be unevenly spaced. The
    neighbours are found by binary search and the mass added by a scatter, ``O(Np log Nq)``: the
    dense form (an ``[Nq, Np]`` matrix of weights) costs a batched update many times more.

    Shapes: ``z_p [Np], probs [Np], z_q [Nq] -> [Nq]``.
    """
    num_atoms = z_q.shape[0]
    z = jnp.clip(z_p, z_q[0], z_q[-1])
    upper = jnp.clip(jnp.searchsorted(z_q, z, side="right", method="scan_unrolled"), 1, num_atoms - 1)
    lower = upper - 1
    to_upper = (z - z_q[lower]) / (z_q[upper] - z_q[lower])
    return jnp.zeros_like(z_q).at[lower].add(probs * (1.0 - to_upper)).at[upper].add(probs * to_upper)


def select_action(x, a):
    """``x[a]`` of ``x [A, ...]`` as a one-hot contraction: the same value, and under ``vmap`` a
    dense product whose gradient is dense too (a gather's is a scatter, slow on CPU)."""
    return jnp.tensordot(jax.nn.one_hot(a, x.shape[0], dtype=x.dtype), x, axes=1)


def categorical_cross_entropy(target_probs, logits):
    """``-sum_i target_probs[i] * log_softmax(logits)[i]``: ``[N], [N] -> []``."""
    return -jnp.sum(target_probs * jax.nn.log_softmax(logits))


def categorical_double_q_learning(
    q_atoms_tm1, q_logits_tm1, a_tm1, r_t, discount_t, q_atoms_t, q_logits_t, q_t_selector
):
    """Categorical (C51) Q-learning loss with the bootstrap action picked by ``q_t_selector``.

    The target distribution puts the probabilities ``softmax(q_logits_t[a*])`` on the shifted
    atoms ``r_t + discount_t * q_atoms_t``, with ``a* = argmax_a q_t_selector[a]``, projected
    onto ``q_atoms_tm1`` (``categorical_l2_project``); the loss is its cross-entropy with
    ``softmax(q_logits_tm1[a_tm1])``. The target is wrapped in ``stop_gradient``; a terminal
    transition (``discount_t = 0``) puts all the mass on the atoms around ``r_t``. Returns the
    per-sample cross-entropy, which prioritised replay also takes as the priority (Rainbow).

    Shapes: ``q_atoms_tm1 [N], q_logits_tm1 [A, N], a_tm1 [], r_t [], discount_t [],
    q_atoms_t [N], q_logits_t [A, N], q_t_selector [A] -> []``.
    """
    best = jnp.argmax(q_t_selector)
    target_atoms = r_t + discount_t * q_atoms_t
    target = categorical_l2_project(target_atoms, jax.nn.softmax(select_action(q_logits_t, best)), q_atoms_tm1)
    return categorical_cross_entropy(jax.lax.stop_gradient(target), select_action(q_logits_tm1, a_tm1))


def categorical_q_learning(q_atoms_tm1, q_logits_tm1, a_tm1, r_t, discount_t, q_atoms_t, q_logits_t):
    """Categorical (C51) Q-learning loss (Bellemare et al. 2017): ``categorical_double_q_learning``
    with the bootstrap action ``argmax_a E[Z_t(a)]`` of the target distribution itself.

    Shapes: ``q_atoms_tm1 [N], q_logits_tm1 [A, N], a_tm1 [], r_t [], discount_t [],
    q_atoms_t [N], q_logits_t [A, N] -> []``.
    """
    q_t = jnp.sum(jax.nn.softmax(q_logits_t) * q_atoms_t, axis=-1)
    return categorical_double_q_learning(q_atoms_tm1, q_logits_tm1, a_tm1, r_t, discount_t, q_atoms_t, q_logits_t, q_t)


def l2_loss(x):
    """``0.5 * x**2`` (elementwise)."""
    return 0.5 * jnp.square(x)


def huber_loss(x, delta: float = 1.0):
    """Huber loss: ``0.5 x**2`` for ``|x| <= delta``, else ``delta * (|x| - 0.5 delta)``."""
    abs_x = jnp.abs(x)
    quadratic = jnp.minimum(abs_x, delta)
    return 0.5 * jnp.square(quadratic) + delta * (abs_x - quadratic)
