"""Tabular Q-learning and its family as pure functions over a ``[N, A]`` table per seed:
Q-learning, SARSA, Expected SARSA and Double Q-learning (van Hasselt 2010), with the
epsilon-greedy and Boltzmann actors of ``jaxdqn.policy``, and value iteration for the exact Q*.

A step of one seed is ``step(state, transition, u, value) -> (state, action)``: it learns from the
transition the env just answered (unless that was a gymnasium NEXT_STEP reset step, which is no
transition) and chooses the action for the successor, in the textbook order (Sutton and Barto
2018, ch. 6): SARSA chooses ``a'`` first and bootstraps from it; the others update first and then
choose from the updated table. ``jaxdqn.host.tabular`` vmaps it over seeds, jits it, and steps the
envs on the host; the uniforms ``u`` come from the host, so the per-step program draws nothing.

Update, with ``d = gamma * (1 - terminated)`` (a truncation bootstraps) and the step size
``alpha_n = alpha / n(s, a)**omega`` after the pair's ``n``-th update (``omega = 0``: constant):

- ``q-learning``: ``Q(s,a) += alpha_n (r + d max_b Q(s',b) - Q(s,a))``;
- ``sarsa``: ``... (r + d Q(s',a') - Q(s,a))`` with ``a'`` the action then taken at ``s'``;
- ``expected-sarsa``: ``... (r + d sum_b pi(b|s') Q(s',b) - Q(s,a))``, ``pi`` the acting policy;
- ``double-q``: with probability 1/2 ``Q_A(s,a) += alpha_n (r + d Q_B(s', argmax_b Q_A(s',b)) -
  Q_A(s,a))``, else the same with A and B swapped; it acts on their mean.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn import policy

ALGORITHMS = ("q-learning", "sarsa", "expected-sarsa", "double-q")
POLICIES = ("epsilon-greedy", "boltzmann")


class TabularState(NamedTuple):
    """One seed's tables. ``q [N, A]`` float32 (``Q_A`` for Double Q-learning), ``q_b [N, A]``
    (``Q_B``; a ``[0, A]`` placeholder otherwise), ``visits [N, A]`` int32 updates of each pair
    (the step size's ``n``), ``step []`` int32 env steps acted."""

    q: jax.Array
    q_b: jax.Array
    visits: jax.Array
    step: jax.Array


class Transition(NamedTuple):
    """What one env step answered, for one seed (each ``[]``): the state and action it was
    taken in, the reward, whether it terminated, the successor, and ``learn`` False for a reset
    step (its action was ignored; no transition)."""

    s: Any
    a: Any
    r: Any
    terminated: Any
    s_next: Any
    learn: Any


def init(num_states: int, num_actions: int, algo: str, q_init: float = 0.0) -> TabularState:
    """Tables filled with ``q_init`` (optimistic if positive)."""
    table = jnp.full((num_states, num_actions), q_init, jnp.float32)
    q_b = table if algo == "double-q" else jnp.zeros((0, num_actions), jnp.float32)
    return TabularState(table, q_b, jnp.zeros((num_states, num_actions), jnp.int32), jnp.zeros((), jnp.int32))


def acting_values(state: TabularState):
    """``[N, A]`` the values the policy acts on: ``Q``, or ``(Q_A + Q_B) / 2`` for Double
    Q-learning (Sutton and Barto act on the sum: the same greedy action)."""
    return (state.q + state.q_b) / 2 if state.q_b.shape[0] else state.q


def masked(q, valid):
    """``q`` with the actions that are not ``valid`` (a state's action mask, ``None``: all
    valid) at ``-inf``."""
    return q if valid is None else jnp.where(valid, q, -jnp.inf)


def pick(among, u):
    """The ``k``-th True entry of ``among [A]`` for ``k = floor(u * count)``: uniform over them
    (``policy.random_actions`` over their count), int32."""
    k = policy.random_actions(u, among.sum())
    return jnp.argmax(jnp.cumsum(among) > k).astype(jnp.int32)


def policy_probabilities(kind: str, q, valid, value):
    """``pi(.|s) [A]`` of the acting policy at values ``q [A]`` over the ``valid [A]`` actions
    (``choose``'s): epsilon-greedy at epsilon ``value``, its greedy mass split among tied maxima,
    or Boltzmann at temperature ``value`` (``policy.boltzmann_weights``)."""
    q = masked(q, valid)
    if kind == "boltzmann":
        weights = policy.boltzmann_weights(q, value)
        return weights / weights.sum()
    ties = q == q.max()
    explore = value / q.shape[-1] if valid is None else value * valid / valid.sum()
    return explore + (1 - value) * ties / ties.sum()


def choose(kind: str, q, valid, value, u):
    """The acting policy's action at values ``q [A]`` over the ``valid [A]`` actions, from
    uniforms ``u [4]``: Boltzmann (``policy.boltzmann`` from ``u[0]``; uniform among ties at
    ``T = 0``), or epsilon-greedy: where ``u[0] < epsilon`` a valid action uniformly (from
    ``u[1]``), else a greedy one, ties broken uniformly (from ``u[3]``). Breaking ties at random
    matters for tables, which start all equal: the first of tied actions would be taken for
    greedy every time (Sutton and Barto break ties randomly)."""
    q = masked(q, valid)
    if kind == "boltzmann":
        return policy.boltzmann(q[None], value, u[:1])[0]
    greedy = pick(q == q.max(), u[3])
    uniform = policy.random_actions(u[1], q.shape[-1]) if valid is None else pick(valid, u[1])
    return jnp.where(u[0] < value, uniform, greedy)


def learn(algo: str, state: TabularState, t: Transition, target_value, coin, valid, *, gamma, alpha, omega):
    """``state`` after the update of ``algo`` from ``t`` (unchanged where ``t.learn`` is False);
    ``target_value`` is the bootstrap ``V(s')`` for the single-table algorithms, ``coin`` (a
    uniform) picks the table Double Q-learning updates, ``valid [N, A]`` the action mask
    (``None``: every action valid)."""
    discount = gamma * (1.0 - t.terminated.astype(jnp.float32))
    n = state.visits[t.s, t.a] + t.learn.astype(jnp.int32)
    step_size = alpha / jnp.maximum(n, 1).astype(jnp.float32) ** omega
    visits = state.visits.at[t.s, t.a].set(n)
    if algo != "double-q":
        td = t.r + discount * target_value - state.q[t.s, t.a]
        q = state.q.at[t.s, t.a].add(jnp.where(t.learn, step_size * td, 0.0))
        return state._replace(q=q, visits=visits)
    update_a = coin < 0.5
    first, second = jnp.where(update_a, state.q, state.q_b), jnp.where(update_a, state.q_b, state.q)
    best = policy.greedy_actions(masked(first[t.s_next], None if valid is None else valid[t.s_next]))
    td = t.r + discount * second[t.s_next, best] - first[t.s, t.a]
    updated = first.at[t.s, t.a].add(jnp.where(t.learn, step_size * td, 0.0))
    q, q_b = jnp.where(update_a, updated, state.q), jnp.where(update_a, state.q_b, updated)
    return state._replace(q=q, q_b=q_b, visits=visits)


def step(state: TabularState, t: Transition, u, value, *, algo: str, kind: str, valid, gamma, alpha, omega):
    """Learn from ``t``, then choose the action at ``t.s_next`` (SARSA: choose first) ->
    ``(state, action [] int32)``; ``u [4]`` uniforms (``u[0]``, ``u[1]``, ``u[3]`` for the
    policy, ``u[2]`` Double Q-learning's coin), ``value`` the policy's epsilon or temperature
    now, ``valid [N, A]`` the actions each state allows (``None``: all)."""
    hyper = dict(gamma=gamma, alpha=alpha, omega=omega)
    allowed = None if valid is None else valid[t.s_next]
    if algo == "sarsa":
        a_next = choose(kind, acting_values(state)[t.s_next], allowed, value, u)
        state = learn(algo, state, t, state.q[t.s_next, a_next], u[2], valid, **hyper)
    else:
        row = state.q[t.s_next]
        if algo == "expected-sarsa":
            weighted = policy_probabilities(kind, row, allowed, value) * row
            target_value = jnp.sum(weighted if allowed is None else jnp.where(allowed, weighted, 0.0))
        else:
            target_value = masked(row, allowed).max()
        state = learn(algo, state, t, target_value, u[2], valid, **hyper)
        a_next = choose(kind, acting_values(state)[t.s_next], allowed, value, u)
    return state._replace(step=state.step + 1), a_next


def make_step(algo: str, kind: str, valid, *, gamma: float, alpha: float, omega: float = 0.0) -> Callable:
    """``step`` of one seed with its constants bound (``jax.vmap`` it over seeds); ``valid [N,
    A]`` bool: the actions each state allows (all True for most envs; every state needs one)."""
    if algo not in ALGORITHMS:
        raise ValueError(f"algo={algo!r} is invalid: choose one of {ALGORITHMS}.")
    if kind not in POLICIES:
        raise ValueError(f"policy={kind!r} is invalid: the tabular actors are {POLICIES}.")
    valid = np.asarray(valid, bool)
    if valid.ndim != 2 or not valid.any(axis=1).all():
        raise ValueError(f"valid of shape {valid.shape}: an [N, A] mask with at least one valid action per state.")
    # every action valid (most envs): no mask in the program, whose per-state picks cost time
    mask = None if valid.all() else jnp.asarray(valid)
    return functools.partial(step, algo=algo, kind=kind, valid=mask, gamma=gamma, alpha=alpha, omega=omega)


def value_iteration(P: dict, gamma: float, tol: float = 1e-10, max_iterations: int = 100_000) -> np.ndarray:
    """``Q* [N, A]`` float64 of a toy-text env's model ``P[s][a] = [(prob, s', r, terminated),
    ...]`` (``env.unwrapped.P``): ``Q(s,a) = sum prob * (r + gamma (1 - terminated) max_b
    Q(s',b))`` iterated to a sup-norm change below ``tol`` (``gamma < 1``, or episodes that end)."""
    num_states, num_actions = len(P), len(P[0])
    entries = [(s, a, p, s2, r, done) for s in P for a in P[s] for p, s2, r, done in P[s][a]]
    s, a, p, s2, r, done = (np.array(column) for column in zip(*entries, strict=True))
    q = np.zeros((num_states, num_actions))
    for _ in range(max_iterations):
        backup = p * (r + gamma * (1.0 - done) * q.max(axis=1)[s2])
        new = np.zeros_like(q)
        np.add.at(new, (s, a), backup)
        if np.abs(new - q).max() < tol:
            return new
        q = new
    raise ValueError(f"value iteration did not converge to tol={tol} in {max_iterations} iterations (gamma={gamma}).")
