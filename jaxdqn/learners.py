"""Learners: the learning rule of a value-based method as one pure loss function.

A ``Learner`` bundles ``loss(params [P], target_params [P], batch: Batch, key, hyper) ->
(per_sample [B], priority [B], metrics {name: []})``. The agent's one update
(``jaxdqn.agent.update``) minimises ``mean_b weights[b] * per_sample[b]`` with the optimiser,
syncs the target network and logs ``metrics`` next to its own ``loss`` and ``grad_norm``; the
replay turns ``priority`` into sampling priorities ``(|priority| + eps)**alpha``. So a new method
(a distributional loss, another target) is a new loss here; the update, the replay and the loop
stay as they are.

- ``hyper``: the member's ``jaxdqn.types.Hyper`` (a sweep's values, traced), or ``None``: the
  values the learner was built with.
- ``key``: a fresh key for every update when ``Learner.draws_noise`` (a learner that samples,
  e.g. noisy networks), else ``None``: a deterministic loss makes the update draw nothing.

``q_learning_loss`` is DQN and Double DQN (van Hasselt et al. 2016) with the Huber or L2 loss.
``LEARNERS`` maps the names ``AgentConfig.learner`` may take to builders ``(AgentConfig,
q_values) -> Learner``; ``make_learner`` looks the config's up, and ``register_learner`` adds one.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdqn import targets
from jaxdqn.config import AgentConfig
from jaxdqn.registry import Registry
from jaxdqn.types import Batch, Hyper


class Learner(NamedTuple):
    """``loss(params, target_params, batch, key, hyper) -> (per_sample [B], priority [B],
    metrics)``; see the module docstring. ``draws_noise``: whether ``loss`` reads its key."""

    loss: Callable
    draws_noise: bool = False


def elementwise_loss(kind: str, td, huber_delta):
    """``targets.huber_loss(td, huber_delta)`` or ``targets.l2_loss(td)`` of ``td [B]``."""
    return targets.huber_loss(td, huber_delta) if kind == "huber" else targets.l2_loss(td)


def q_learning_loss(
    params,
    target_params,
    batch: Batch,
    key,
    hyper: Hyper | None,
    *,
    q_values: Callable,
    double: bool,
    loss: str,
    huber_delta: float,
):
    """The one-step (or, folded into ``batch``, n-step) Q-learning loss.

    ``td = r_t + discount_t * q_target(obs_t)[a*] - q(obs_tm1)[a_tm1]`` with ``a* = argmax_a
    q_target(obs_t)`` (``targets.q_learning``) or, with ``double``, ``a* = argmax_a q(obs_t)``
    (``targets.double_q_learning``: the online network picks, the target network values).
    Returns ``(loss(td) [B], |td| [B], {q_mean, q_max, td_abs_mean})``. ``q_values(params [P],
    obs [N, ...]) -> [N, A]`` is the agent's network; ``key`` is unused.
    """
    delta = huber_delta if hyper is None else hyper.huber_delta
    q_t_value = q_values(target_params, batch.obs_t)
    if double:
        # One online pass over both observation batches; the selector gets no gradient.
        both = q_values(params, jnp.concatenate([batch.obs_tm1, batch.obs_t]))
        q_tm1, q_t_selector = jnp.split(both, 2)
        td = jax.vmap(targets.double_q_learning)(
            q_tm1, batch.a_tm1, batch.r_t, batch.discount_t, q_t_value, jax.lax.stop_gradient(q_t_selector)
        )
    else:
        q_tm1 = q_values(params, batch.obs_tm1)
        td = jax.vmap(targets.q_learning)(q_tm1, batch.a_tm1, batch.r_t, batch.discount_t, q_t_value)
    td_abs = jnp.abs(td)
    metrics = {"q_mean": jnp.mean(q_tm1), "q_max": jnp.max(q_tm1), "td_abs_mean": jnp.mean(td_abs)}
    return elementwise_loss(loss, td, delta), td_abs, metrics


def q_learning(cfg: AgentConfig, q_values: Callable) -> Learner:
    """``q_learning_loss`` with ``cfg.double``, ``cfg.loss`` and ``cfg.huber_delta``, bound to the
    network's ``q_values(params, obs)``."""
    loss = functools.partial(
        q_learning_loss, q_values=q_values, double=cfg.double, loss=cfg.loss, huber_delta=cfg.huber_delta
    )
    return Learner(loss=loss)


# name -> builder (cfg: AgentConfig, q_values) -> Learner
LEARNERS = Registry("learner", "jaxdqn.learners.register_learner", {"q_learning": q_learning})
# ``@register_learner(name)`` over a builder makes it ``AgentConfig(learner=name)``; register it
# before a run that names it is built or resumed
register_learner = LEARNERS.register


def make_learner(cfg: AgentConfig, q_values: Callable) -> Learner:
    """The learner ``cfg.learner`` names, bound to the network's ``q_values(params, obs)``."""
    return LEARNERS.lookup(cfg.learner)(cfg, q_values)
