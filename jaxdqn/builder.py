"""The edge between configuration and pieces: the one module that reads ``TrainConfig`` sections
and calls the pure builders with plain arguments.

The pieces (``jaxdqn.agent``, ``jaxdqn.replay``, ``jaxdqn.actors``, ``jaxdqn.core``) take keyword
arguments and know no config class; the configs (``jaxdqn.config``) know no piece. A registered
builder (a learner, an actor) names the settings it reads in its signature, and ``settings_for``
passes it those fields of its config section, so a fork's builder with a new keyword needs a
config field of that name and nothing here.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable

import jax
import numpy as np

from jaxdqn import core as core_lib
from jaxdqn.actors import ACTORS, Actor, make_actor
from jaxdqn.agent.agent import Agent, make_agent, make_optimizer
from jaxdqn.agent.host_forward import supports
from jaxdqn.agent.learners import LEARNERS
from jaxdqn.agent.networks import QNetwork, make_network
from jaxdqn.config import TrainConfig
from jaxdqn.policy import beta_schedule
from jaxdqn.replay.buffer import Replay, make_replay


def fields_of(section) -> dict:
    """A config section's fields as a dict, not deep-copied (``dataclasses.asdict`` would copy)."""
    return {field.name: getattr(section, field.name) for field in dataclasses.fields(section)}


def settings_for(builder: Callable, section, exclude: tuple[str, ...] = ()) -> dict:
    """The fields of the config ``section`` that ``builder`` takes as keyword arguments (every
    field but ``exclude`` where it takes ``**settings``)."""
    fields = {name: value for name, value in fields_of(section).items() if name not in exclude}
    parameters = inspect.signature(builder).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return fields
    named = {n for n, p in parameters.items() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    return {name: value for name, value in fields.items() if name in named}


# the names make_agent takes itself (read off its signature); the other AgentConfig fields are its
# learner's settings
AGENT_OWN_FIELDS = tuple(
    name for name, p in inspect.signature(make_agent).parameters.items() if p.kind is not p.VAR_KEYWORD
)


def network_from(
    cfg: TrainConfig, num_actions: int, obs_shape: tuple[int, ...] | None = None, num_states: int | None = None
) -> QNetwork:
    """The Q-network ``cfg.network`` describes."""
    return make_network(num_actions, obs_shape=obs_shape, num_states=num_states, **fields_of(cfg.network))


def agent_from(cfg: TrainConfig, network: QNetwork) -> Agent:
    """The agent of ``cfg.agent`` and ``cfg.optim`` on ``network``: its learner built with the
    ``AgentConfig`` fields the learner's builder names."""
    fields = fields_of(cfg.agent)
    own = {name: value for name, value in fields.items() if name in AGENT_OWN_FIELDS}
    learner_settings = settings_for(LEARNERS.lookup(cfg.agent.learner), cfg.agent, exclude=AGENT_OWN_FIELDS)
    return make_agent(network, make_optimizer(**fields_of(cfg.optim)), **own, **learner_settings)


def actor_from(cfg: TrainConfig, num_actions: int) -> Actor:
    """The actor of ``cfg.explore`` (unset epsilons resolved for the network: 0 for noisy nets),
    its schedule over the run's vector steps."""
    explore = cfg.explore.resolved(cfg.network.noisy)
    settings = settings_for(ACTORS.lookup(explore.policy), explore, exclude=("policy",))
    return make_actor(explore.policy, cfg.schedule_horizon // cfg.num_envs, num_actions, **settings)


def replay_from(cfg: TrainConfig, frame_stack: int = 1) -> Replay:
    """The replay of ``cfg.replay`` for ``cfg.num_envs`` envs, its priorities synced once per
    update (every ``train_freq`` env steps)."""
    rc = cfg.replay
    return make_replay(
        capacity=rc.capacity,
        num_envs=cfg.num_envs,
        n_step=rc.n_step,
        gamma=rc.gamma,
        prioritized=rc.prioritized,
        mode=rc.mode,
        alpha=rc.alpha,
        beta0=rc.beta0,
        priority_eps=rc.priority_eps,
        sync_every=-(-cfg.loop.train_freq // cfg.num_envs),
        frame_stack=frame_stack,
    )


def build_core(
    cfg: TrainConfig,
    num_actions: int,
    num_members: int | None = None,
    obs_shape: tuple[int, ...] | None = None,
    frame_stack: int = 1,
    num_states: int | None = None,
) -> core_lib.Core:
    """Wire the pure pieces that ``cfg`` describes for ``num_members`` members (default:
    ``cfg.num_seeds``) and observations of ``obs_shape`` (which picks the torso) that stack
    ``frame_stack`` frames on their last axis (stored once each by the replay), or are the
    integer states of a ``Discrete`` space of ``num_states``; the exploration schedule runs per
    vector step."""
    network = network_from(cfg, num_actions, obs_shape, num_states)
    acts_on_host = cfg.loop.host_acting and supports(network)
    actor_placement, learner_placement = core_lib.placements(num_members or cfg.num_seeds, acts_on_host)
    replay = replay_from(cfg, frame_stack)
    vector_steps = cfg.schedule_horizon // cfg.num_envs
    return core_lib.make_core(
        agent=agent_from(cfg, network),
        replay=replay,
        num_envs=cfg.num_envs,
        batch_size=cfg.replay.batch_size,
        actor=actor_from(cfg, num_actions),
        beta_fn=beta_schedule(vector_steps) if replay.prioritized else None,
        gradient_steps=cfg.loop.gradient_steps,
        host_acting=cfg.loop.host_acting,
        actor_placement=actor_placement,
        learner_placement=learner_placement,
        # sizes a noisy network's acting noise (its size depends on the shape only)
        example_obs=None if obs_shape is None else jax.ShapeDtypeStruct(tuple(obs_shape), np.float32),
    )
