"""Learners: the learning rule of a value-based method as one pure loss function.

A ``Learner`` bundles ``loss(params, target_params, batch: Batch, key, hyper) ->
(per_sample [B], priority [B], metrics {name: []})`` and the hyperparameters it reads
(``hyperparameters``, name -> built value). The agent's one update
(``jaxdqn.agent.agent.update``) minimises ``mean_b weights[b] * per_sample[b]`` with the optimiser,
syncs the target network and logs ``metrics`` next to its own ``loss`` and ``grad_norm``; the
replay turns ``priority`` into sampling priorities ``(|priority| + eps)**alpha``. So a new method
(a distributional loss, another target) is a new loss here; the update, the replay and the loop
stay as they are.

- ``hyper``: the member's values of ``Learner.hyperparameters`` (``{name: []}`` float32,
  traced). The agent keeps them in ``AgentState.learner_hyper``, so members of one sweep may
  differ in them (``jaxdqn sweep learner.NAME=...``) while one program serves all: a learner
  with a hyperparameter of its own declares it here and reads it from ``hyper``, and no other
  module changes.
- ``key``: a fresh key for every update when ``Learner.draws_noise`` (a learner that samples,
  e.g. noisy networks), else ``None``: a deterministic loss makes the update draw nothing.

``q_learning_loss`` is DQN and Double DQN (van Hasselt et al. 2016) with the Huber or L2 loss;
``categorical_loss`` is their distributional form (C51, Bellemare et al. 2017). The
``q_learning`` learner is the one or the other as the network's head is scalar or categorical,
so ``--network.distributional`` alone makes a run C51. With noisy layers each network pass of a
loss (online, selector, target) draws its own noise from the update's key (``pass_keys``).
``LEARNERS`` maps the names ``AgentConfig.learner`` may take to builders ``(q_values, **settings)
-> Learner``, where ``q_values`` is the agent's ``jaxdqn.agent.QFunction`` (callable as
``q_values(params, obs, key=None)``) and the settings are keyword arguments (a run passes the
``AgentConfig`` fields a builder names); ``make_learner`` looks one up, and ``register_learner``
adds one.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdqn import targets
from jaxdqn.agent.networks import expected_q
from jaxdqn.registry import Registry
from jaxdqn.types import Batch


class Learner(NamedTuple):
    """``loss(params, target_params, batch, key, hyper) -> (per_sample [B], priority [B],
    metrics)``; see the module docstring. ``draws_noise``: whether ``loss`` reads its key.
    ``hyperparameters``: the values ``hyper`` holds, at the values the learner was built with.
    ``noise_passes``: the network passes ``P`` that ``loss`` gives noise of their own
    (``pass_keys(key, P)``), which the agent draws one update ahead (``DrawnNoise``)."""

    loss: Callable
    draws_noise: bool = False
    hyperparameters: Mapping[str, float] = MappingProxyType({})
    noise_passes: int = 3


class DrawnNoise(NamedTuple):
    """A noisy network's noise for one update, drawn before it: ``rows [P, D]``, one ``[D]``
    draw of ``networks.noise_factors`` per pass, the draws the update's key would make
    (``pass_keys`` hands out one row each, ``QFunction`` applies it). Drawn inside the update,
    XLA:CPU fuses the draw into a noisy layer's ``x * f_in`` and recomputes every factor once per
    batch row; as an input of the update, each factor is computed once."""

    rows: jax.Array


def elementwise_loss(kind: str, td, huber_delta):
    """``targets.huber_loss(td, huber_delta)`` or ``targets.l2_loss(td)`` of ``td [B]``."""
    return targets.huber_loss(td, huber_delta) if kind == "huber" else targets.l2_loss(td)


def pass_keys(key, count: int) -> tuple:
    """``count`` independent keys for the network passes of one loss, or ``None`` for each when
    ``key`` is ``None`` (a deterministic network: every pass uses the mean weights); of a
    ``DrawnNoise``, its first ``count`` rows, one ``DrawnNoise`` each."""
    if key is None:
        return (None,) * count
    if isinstance(key, DrawnNoise):
        if key.rows.shape[0] < count:
            raise ValueError(
                f"the loss asks for {count} noise passes, but the learner declares noise_passes={key.rows.shape[0]}."
            )
        return tuple(DrawnNoise(key.rows[i]) for i in range(count))
    return tuple(jax.random.split(key, count))


def selector_q_values(q_values: Callable, params, obs_t, key):
    """Double Q-learning's selector: the online network's ``q(obs_t) [B, A]``, with no gradient.

    It is a pass of its own over ``stop_gradient(params)``, so the update's backward pass leaves
    it out. Folded into the online pass over ``obs_tm1`` (one pass over both batches), it would
    not: the backward would run over its rows too, their zero cotangents an array like any other.
    """
    return q_values(jax.lax.stop_gradient(params), obs_t, key)


def q_learning_loss(
    params,
    target_params,
    batch: Batch,
    key,
    hyper: Mapping,
    *,
    q_values: Callable,
    double: bool,
    loss: str,
):
    """The one-step (or, folded into ``batch``, n-step) Q-learning loss.

    ``td = r_t + discount_t * q_target(obs_t)[a*] - q(obs_tm1)[a_tm1]`` with ``a* = argmax_a
    q_target(obs_t)`` (``targets.q_learning``) or, with ``double``, ``a* = argmax_a q(obs_t)``
    (``targets.double_q_learning``: the online network picks, the target network values).
    Returns ``(loss(td) [B], |td| [B], {q_mean, q_max, q_state_std, td_abs_mean})``. ``q_values(params,
    obs [N, ...], key) -> [N, A]`` is the agent's network; ``key`` (noisy layers only) gives the
    online, selector and target passes independent noise; ``hyper["huber_delta"]`` is the Huber
    loss's threshold.
    """
    online_key, selector_key, target_key = pass_keys(key, 3)
    q_t_value = q_values(target_params, batch.obs_t, target_key)
    q_tm1 = q_values(params, batch.obs_tm1, online_key)
    if double:
        q_t_selector = selector_q_values(q_values, params, batch.obs_t, selector_key)
        td = jax.vmap(targets.double_q_learning)(
            q_tm1, batch.a_tm1, batch.r_t, batch.discount_t, q_t_value, q_t_selector
        )
    else:
        td = jax.vmap(targets.q_learning)(q_tm1, batch.a_tm1, batch.r_t, batch.discount_t, q_t_value)
    td_abs = jnp.abs(td)
    metrics = {**value_metrics(q_tm1), "td_abs_mean": jnp.mean(td_abs)}
    return elementwise_loss(loss, td, hyper["huber_delta"]), td_abs, metrics


def value_metrics(q_tm1: jax.Array) -> dict[str, jax.Array]:
    """What the red-flag checks read of the batch's Q-values ``q_tm1 [B, A]``: their mean and
    max, and ``q_state_std``, the std over the batch of ``max_a Q(s, a)``, which is 0 exactly
    when the network ignores its input (dead units)."""
    return {"q_mean": jnp.mean(q_tm1), "q_max": jnp.max(q_tm1), "q_state_std": jnp.std(jnp.max(q_tm1, axis=-1))}


def categorical_loss(params, target_params, batch: Batch, key, hyper: Mapping, *, q_values, double: bool):
    """C51's loss (Bellemare et al. 2017): the cross-entropy of the projected target distribution
    (``targets.categorical_q_learning``; with ``double``, ``targets.categorical_double_q_learning``
    with the online network's Q as selector, as in Rainbow).

    ``q_values`` is the agent's ``QFunction`` over a ``CategoricalHead`` (``q_values.logits``,
    ``q_values.support``); the support is the same at ``tm1`` and ``t``, and n-step returns
    arrive folded into ``r_t``/``discount_t``. Returns ``(cross-entropy [B], cross-entropy [B],
    {q_mean, q_max, q_state_std, cross_entropy_mean})``: the priority of prioritised replay is the
    cross-entropy (Rainbow's choice). ``hyper`` is unused.
    """
    online_key, selector_key, target_key = pass_keys(key, 3)
    atoms = jnp.asarray(q_values.support)
    logits_tm1 = q_values.logits(params, batch.obs_tm1, online_key)
    logits_t = q_values.logits(target_params, batch.obs_t, target_key)
    if double:
        q_t_selector = selector_q_values(q_values, params, batch.obs_t, selector_key)
        cross_entropy = jax.vmap(targets.categorical_double_q_learning, in_axes=(None, 0, 0, 0, 0, None, 0, 0))(
            atoms, logits_tm1, batch.a_tm1, batch.r_t, batch.discount_t, atoms, logits_t, q_t_selector
        )
    else:
        cross_entropy = jax.vmap(targets.categorical_q_learning, in_axes=(None, 0, 0, 0, 0, None, 0))(
            atoms, logits_tm1, batch.a_tm1, batch.r_t, batch.discount_t, atoms, logits_t
        )
    q_tm1 = expected_q(logits_tm1, atoms)
    metrics = {**value_metrics(q_tm1), "cross_entropy_mean": jnp.mean(cross_entropy)}
    return cross_entropy, cross_entropy, metrics


def q_learning(q_values: Callable, *, double: bool = False, loss: str = "l2", huber_delta: float = 1.0) -> Learner:
    """Q-learning (Double Q-learning with ``double``), bound to the network's ``q_values``:
    ``categorical_loss`` where the network's head is categorical (``q_values.support`` is set),
    else ``q_learning_loss`` with the ``loss`` (``"l2"`` or ``"huber"``) and ``huber_delta``."""
    if getattr(q_values, "support", None) is not None:
        return Learner(loss=functools.partial(categorical_loss, q_values=q_values, double=double))
    per_sample = functools.partial(q_learning_loss, q_values=q_values, double=double, loss=loss)
    return Learner(loss=per_sample, hyperparameters=MappingProxyType({"huber_delta": huber_delta}))


# name -> builder (q_values, **settings) -> Learner; a run passes a builder the ``AgentConfig``
# fields its signature names (``jaxdqn.builder.settings_for``)
LEARNERS = Registry("learner", "jaxdqn.agent.learners.register_learner", {"q_learning": q_learning})
# ``@register_learner(name)`` over a builder makes it ``AgentConfig(learner=name)``; register it
# before a run that names it is built or resumed
register_learner = LEARNERS.register


def make_learner(name: str, q_values: Callable, **settings) -> Learner:
    """The learner registered as ``name``, bound to the network's ``q_values(params, obs)`` with
    its ``settings`` (keyword arguments of its builder)."""
    return LEARNERS.lookup(name)(q_values, **settings)
