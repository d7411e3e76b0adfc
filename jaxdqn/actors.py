"""Actors: how a member turns Q-values and random numbers into actions, one seam.

An actor's randomness comes in blocks: ``jaxdqn.core`` draws ``noise [K, E, W]`` (uniforms in
[0, 1), or standard normals) and the scheduled values ``[K]`` (epsilon, a temperature) of the
next ``K`` vector steps in one call, because a per-step program that contains device RNG costs
several times more than one that reads an array. The host then acts from them step by step, on
Q-values it computed in numpy (``jaxdqn.agent.host_forward``) or fetched from the device.

An ``Actor`` bundles:

- ``noise_width``: ``W``, the random numbers each env uses per step;
- ``draw(key, shape) -> noise`` float32 (jnp): their distribution, ``jax.random.uniform`` or
  ``jax.random.normal``;
- ``value_name``: what the scheduled value is called in the logs (``"epsilon"``);
- ``schedule(env_step [K] int32, hyper) -> [K] float32`` (jnp, traced): the value at each
  vector step, from the member's values of ``hyperparameters``;
- ``hyperparameters``: name -> built value of what ``schedule`` reads (the start and end of the
  annealed value and ``exploration_fraction``); ``TrainState.actor_hyper`` holds each member's,
  so a sweep may vary them;
- ``prepare(noise [..., K, E, W], value [..., K], num_actions, xp) -> plan``: whatever a block's
  decisions need that no Q-value changes (a NamedTuple of ``[K, ..., E]`` arrays, step first, so
  that step ``k``'s part is the cheapest of views, ``leaf[k]``), made once per block;
- ``needs_q(plan) -> [K] bool`` (numpy): whether step ``k`` needs Q-values at all (any env of any
  member); where not, ``choose`` gets ``q=None`` and no Q-value is computed;
- ``choose(plan, k, q [..., E, A] | None, xp) -> actions [..., E] int32``: step ``k``'s actions.

``xp`` is the array namespace: ``numpy`` on the host, ``jax.numpy`` in traced code, with the same
float32 arithmetic, so the two give the same actions (``act``; the tests hold them equal).

``ACTORS`` maps the names ``ExplorationConfig.policy`` may take to builders ``(horizon,
num_actions, **settings) -> Actor`` (``horizon``: the schedules' length in vector steps; the
settings are keyword arguments, and a run passes the ``ExplorationConfig`` fields a builder
names); ``make_actor`` looks one up, and ``register_actor`` adds one. Built in:
``epsilon-greedy``, ``boltzmann`` and ``value-noise`` (``jaxdqn.policy`` holds their arithmetic).
Noisy nets need no actor noise: they explore through the network's own (``--network.noisy``,
with epsilon at 0), and any of these actors may act on a noisy network's Q-values as well.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn import policy
from jaxdqn.registry import Registry


class Actor(NamedTuple):
    """An acting rule; see the module docstring."""

    noise_width: int
    value_name: str
    schedule: Callable
    prepare: Callable
    needs_q: Callable
    choose: Callable
    draw: Callable = jax.random.uniform
    hyperparameters: Mapping[str, float] = MappingProxyType({})


def act(actor: Actor, q, noise, value, xp=jnp):
    """One step of ``actor``: ``q [..., E, A]``, ``noise [..., E, W]``, ``value [...]`` ->
    ``actions [..., E]`` int32 (``prepare`` on a block of one step, then ``choose``)."""
    plan = actor.prepare(noise[..., None, :, :], value[..., None], q.shape[-1], xp)
    return actor.choose(plan, 0, q, xp)


class EpsilonPlan(NamedTuple):
    """An epsilon-greedy block's decisions: ``explores [K, ..., E]`` bool (``u_explore <
    epsilon``) and the uniform actions ``random_actions [K, ..., E]`` int32 taken there."""

    explores: Any
    random_actions: Any


def epsilon_prepare(noise, epsilon, num_actions: int, xp=jnp) -> EpsilonPlan:
    """``noise[..., 0] < epsilon`` decides exploring, ``floor(noise[..., 1] * A)`` is the action
    (``policy.epsilon_greedy``'s arithmetic, split so the block is decided once)."""
    steps_first = noise.ndim - 3  # the K axis moves to the front
    explores = xp.moveaxis(noise[..., 0] < epsilon[..., None], steps_first, 0)
    random_actions = xp.moveaxis(policy.random_actions(noise[..., 1], num_actions, xp=xp), steps_first, 0)
    if xp is np:  # contiguous per step
        explores, random_actions = np.ascontiguousarray(explores), np.ascontiguousarray(random_actions)
    return EpsilonPlan(explores, random_actions)


def epsilon_needs_q(plan: EpsilonPlan) -> np.ndarray:
    """``[K]``: some env of some member acts greedily at step ``k``. Early in training, at epsilon
    near 1, most steps need no Q-value at all."""
    explores = np.asarray(plan.explores)
    return np.asarray(~explores.reshape(explores.shape[0], -1).all(axis=1))


def epsilon_choose(plan: EpsilonPlan, k: int, q, xp=jnp):
    """Step ``k``: the random action where an env explores, else ``argmax_a q``."""
    if q is None:
        return plan.random_actions[k]
    return xp.where(plan.explores[k], plan.random_actions[k], policy.greedy_actions(q, xp))


def annealed(value_fn: Callable, start: str, end: str) -> Callable:
    """An actor's ``schedule``: ``value_fn(env_step, start, end, exploration_fraction)``
    (``policy.anneal_schedule``) between the member's values named ``start`` and ``end``."""

    def schedule(env_step, hyper: Mapping):
        value = value_fn(env_step, hyper[start], hyper[end], hyper["exploration_fraction"])
        return value.astype(jnp.float32)

    return schedule


def schedule_values(**values: float) -> Mapping[str, float]:
    """An actor's ``hyperparameters``: its schedule's values as floats (read-only)."""
    return MappingProxyType({name: float(value) for name, value in values.items()})


def epsilon_greedy(
    epsilon_fn: Callable, *, start_e: float = 1.0, end_e: float = 0.05, exploration_fraction: float = 0.5
) -> Actor:
    """Epsilon-greedy (Mnih et al. 2015): the greedy action w.p. ``1 - epsilon``, else a uniform
    one; ``epsilon_fn(env_step, start_e, end_e, exploration_fraction)`` is the schedule
    (``policy.anneal_schedule``), read from each member's values (built at these)."""
    return Actor(
        noise_width=2,
        value_name="epsilon",
        schedule=annealed(epsilon_fn, "start_e", "end_e"),
        prepare=epsilon_prepare,
        needs_q=epsilon_needs_q,
        choose=epsilon_choose,
        hyperparameters=schedule_values(start_e=start_e, end_e=end_e, exploration_fraction=exploration_fraction),
    )


class ScaledNoise(NamedTuple):
    """A block of a rule that acts on every step: its random numbers ``noise [K, ..., E, W]``
    and the scheduled value ``scale [K, ..., 1]`` (temperature, noise scale), step first."""

    noise: Any
    scale: Any


def scaled_noise_prepare(noise, value, num_actions: int, xp=jnp) -> ScaledNoise:
    """Moves the step axis first; nothing is decided before the Q-values are known."""
    steps_first = noise.ndim - 3
    noise, scale = xp.moveaxis(noise, steps_first, 0), xp.moveaxis(value, -1, 0)[..., None]
    if xp is np:
        noise = np.ascontiguousarray(noise)
    return ScaledNoise(noise, scale)


def every_step_needs_q(plan: ScaledNoise) -> np.ndarray:
    """``[K]`` all True: every action of these rules depends on the Q-values."""
    return np.ones(plan.noise.shape[0], bool)


def boltzmann_choose(plan: ScaledNoise, k: int, q, xp=jnp):
    """Step ``k``: ``policy.boltzmann`` with the step's uniform and temperature."""
    return policy.boltzmann(q, plan.scale[k], plan.noise[k][..., 0], xp)


def value_noise_choose(plan: ScaledNoise, k: int, q, xp=jnp):
    """Step ``k``: ``policy.value_noise`` with the step's normals and noise scale."""
    return policy.value_noise(q, plan.scale[k], plan.noise[k], xp)


def boltzmann(
    temperature_fn: Callable,
    *,
    start_temperature: float = 1.0,
    end_temperature: float = 0.01,
    exploration_fraction: float = 0.5,
) -> Actor:
    """Boltzmann (softmax) exploration: ``pi(a|s) ~ exp(Q(s, a) / T)``, one uniform per choice
    (``policy.boltzmann``), ``T`` from ``temperature_fn(env_step, start_temperature,
    end_temperature, exploration_fraction)``."""
    return Actor(
        noise_width=1,
        value_name="temperature",
        schedule=annealed(temperature_fn, "start_temperature", "end_temperature"),
        prepare=scaled_noise_prepare,
        needs_q=every_step_needs_q,
        choose=boltzmann_choose,
        hyperparameters=schedule_values(
            start_temperature=start_temperature,
            end_temperature=end_temperature,
            exploration_fraction=exploration_fraction,
        ),
    )


def value_noise(
    eta_fn: Callable,
    num_actions: int,
    *,
    start_eta: float = 1.0,
    end_eta: float = 0.01,
    exploration_fraction: float = 0.5,
) -> Actor:
    """Value-noise exploration: ``argmax_a (Q(s, a) + eta * z_a)``, ``z`` standard normal per
    action (``policy.value_noise``), ``eta`` from ``eta_fn(env_step, start_eta, end_eta,
    exploration_fraction)``."""
    return Actor(
        noise_width=num_actions,
        value_name="eta",
        schedule=annealed(eta_fn, "start_eta", "end_eta"),
        prepare=scaled_noise_prepare,
        needs_q=every_step_needs_q,
        choose=value_noise_choose,
        draw=jax.random.normal,
        hyperparameters=schedule_values(
            start_eta=start_eta, end_eta=end_eta, exploration_fraction=exploration_fraction
        ),
    )


def epsilon_greedy_of(
    horizon: int,
    num_actions: int,
    *,
    schedule: str = "linear",
    start_e: float = 1.0,
    end_e: float = 0.05,
    exploration_fraction: float = 0.5,
) -> Actor:
    """``epsilon_greedy`` with its ``schedule`` shape (``policy.anneal_schedule``) over
    ``horizon`` vector steps."""
    return epsilon_greedy(
        policy.anneal_schedule(schedule, horizon),
        start_e=start_e,
        end_e=end_e,
        exploration_fraction=exploration_fraction,
    )


def boltzmann_of(
    horizon: int,
    num_actions: int,
    *,
    schedule: str = "linear",
    start_temperature: float = 1.0,
    end_temperature: float = 0.01,
    exploration_fraction: float = 0.5,
) -> Actor:
    """``boltzmann`` with its ``schedule`` shape over ``horizon`` vector steps."""
    return boltzmann(
        policy.anneal_schedule(schedule, horizon),
        start_temperature=start_temperature,
        end_temperature=end_temperature,
        exploration_fraction=exploration_fraction,
    )


def value_noise_of(
    horizon: int,
    num_actions: int,
    *,
    schedule: str = "linear",
    start_eta: float = 1.0,
    end_eta: float = 0.01,
    exploration_fraction: float = 0.5,
) -> Actor:
    """``value_noise`` for ``num_actions`` actions, its ``schedule`` shape over ``horizon``."""
    return value_noise(
        policy.anneal_schedule(schedule, horizon),
        num_actions,
        start_eta=start_eta,
        end_eta=end_eta,
        exploration_fraction=exploration_fraction,
    )


# name -> builder (horizon, num_actions, **settings) -> Actor; a run passes a builder the
# ``ExplorationConfig`` fields its signature names (``jaxdqn.builder.settings_for``)
ACTORS = Registry(
    "policy",
    "jaxdqn.actors.register_actor",
    {"epsilon-greedy": epsilon_greedy_of, "boltzmann": boltzmann_of, "value-noise": value_noise_of},
)
# ``@register_actor(name)`` over a builder makes it ``ExplorationConfig(policy=name)``; register it
# before a run that names it is built or resumed
register_actor = ACTORS.register


def make_actor(name: str, horizon: int, num_actions: int, **settings) -> Actor:
    """The actor registered as ``name`` for ``num_actions`` actions, its schedule over
    ``horizon`` vector steps, with its ``settings`` (keyword arguments of its builder)."""
    return ACTORS.lookup(name)(horizon, num_actions, **settings)
