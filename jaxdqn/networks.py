"""Q-networks in flax.linen: a torso that embeds observations and a head that reads out Q.

``QNetwork(torso, head)`` maps ``[B, *obs_shape] -> [B, A]``. Heads only see the torso's
features, so a new head (distributional, noisy) is a new module passed to ``QNetwork``; the agent
and the loop never change.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

from jaxdqn.config import NetworkConfig


class MLP(nn.Module):
    """Flatten ``[B, ...] -> [B, D]``, then Dense + activation per hidden size."""

    hidden_sizes: Sequence[int]
    activation: str = "relu"

    @nn.compact
    def __call__(self, x):
        act = getattr(nn, self.activation)
        x = x.reshape((x.shape[0], -1))
        for width in self.hidden_sizes:
            x = act(nn.Dense(width)(x))
        return x


class QHead(nn.Module):
    """Linear read-out: features ``[B, F] -> Q [B, A]``."""

    num_actions: int

    @nn.compact
    def __call__(self, features):
        return nn.Dense(self.num_actions)(features)


class DuelingHead(nn.Module):
    """Dueling read-out (Wang et al. 2016): ``Q = V + (A - mean_a A)``.

    ``V`` [B, 1] and ``A`` [B, A] are linear streams from the shared torso features, so the
    advantages entering Q have zero mean over actions for every state.
    """

    num_actions: int

    @nn.compact
    def __call__(self, features):
        value = nn.Dense(1, name="value")(features)
        advantage = nn.Dense(self.num_actions, name="advantage")(features)
        return value + advantage - advantage.mean(axis=-1, keepdims=True)


class QNetwork(nn.Module):
    """``obs [B, *obs_shape]`` (any dtype, cast to float32) ``-> Q [B, A]``."""

    torso: nn.Module
    head: nn.Module

    def __call__(self, obs):
        return self.head(self.torso(obs.astype(jnp.float32)))


def make_network(cfg: NetworkConfig, num_actions: int) -> QNetwork:
    """Build the MLP Q-network that ``cfg`` describes for ``num_actions`` actions."""
    head_type = DuelingHead if cfg.dueling else QHead
    return QNetwork(torso=MLP(cfg.hidden_sizes, cfg.activation), head=head_type(num_actions))
