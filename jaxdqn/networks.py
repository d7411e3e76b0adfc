"""Q-networks in flax.linen: a torso that embeds observations and a head that reads out Q.

``QNetwork(torso, head)`` maps ``[B, *obs_shape] -> [B, A]``. Heads only see the torso's
features, so a new head (distributional, noisy) is a new module passed to ``QNetwork``; the agent
and the loop never change. Torsos: an MLP for vectors, the MinAtar CNN for small grids and the
Nature CNN for frames, picked from the observation shape unless ``NetworkConfig.torso`` names one.
Inputs are scaled on device: uint8 frames to [0, 1] (``/ 255``), bool grids to 0/1, floats as they
are, so the replay keeps the compact dtype.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxdqn.config import NetworkConfig


def relu(x):
    """``max(x, 0)`` written as a select: the values and gradient of ``flax.linen.relu`` (0 at 0),
    NaN passed on. XLA:CPU's YNN fusions take a select as it is but materialise ``max``'s
    broadcast zero (a ``[B, width]`` array per layer), so a many-seed update is cheaper this
    way."""
    return jnp.where(x <= 0, jnp.zeros_like(x), x)


def activation(name: str):
    """The activation called ``name`` in ``flax.linen`` (``relu``: this module's ``relu``)."""
    return relu if name == "relu" else getattr(nn, name)


class MLP(nn.Module):
    """Flatten ``[B, ...] -> [B, D]``, then Dense + activation per hidden size."""

    hidden_sizes: Sequence[int]
    activation: str = "relu"

    @nn.compact
    def __call__(self, x):
        act = activation(self.activation)
        x = x.reshape((x.shape[0], -1))
        for width in self.hidden_sizes:
            x = act(nn.Dense(width)(x))
        return x


class MinAtarCNN(nn.Module):
    """The MinAtar DQN torso (Young & Tian 2019): Conv 16 3x3 stride 1 (VALID) + ReLU, flatten,
    Dense 128 + ReLU. ``[B, 10, 10, C] -> [B, 128]``."""

    @nn.compact
    def __call__(self, x):
        x = relu(nn.Conv(16, (3, 3), strides=1, padding="VALID")(x))
        return relu(nn.Dense(128)(x.reshape((x.shape[0], -1))))


class NatureCNN(nn.Module):
    """The Nature DQN torso (Mnih et al. 2015): Conv 32 8x8/4, 64 4x4/2, 64 3x3/1 (VALID, ReLU),
    flatten, Dense 512 + ReLU. ``[B, 84, 84, C] -> [B, 512]`` (channels last)."""

    @nn.compact
    def __call__(self, x):
        for features, kernel, stride in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):
            x = relu(nn.Conv(features, (kernel, kernel), strides=stride, padding="VALID")(x))
        return relu(nn.Dense(512)(x.reshape((x.shape[0], -1))))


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


def scale_inputs(obs):
    """float32 network inputs: uint8 frames ``/ 255`` to [0, 1]; bool and float as they are."""
    return obs.astype(jnp.float32) / 255.0 if obs.dtype == jnp.uint8 else obs.astype(jnp.float32)


class QNetwork(nn.Module):
    """``obs [B, *obs_shape]`` (scaled by ``scale_inputs``) ``-> Q [B, A]``."""

    torso: nn.Module
    head: nn.Module

    def __call__(self, obs):
        return self.head(self.torso(scale_inputs(obs)))


NATURE_MIN_SIDE = 36  # the smallest frame side the Nature CNN's VALID convolutions accept


def param_shapes(network: nn.Module, obs: jax.ShapeDtypeStruct):
    """The shapes of ``network``'s flax parameters for observations like ``obs [N, *obs_shape]``
    (traced only: nothing is computed or compiled)."""
    return jax.eval_shape(lambda x: network.init(jax.random.key(0), x), obs)


def pick_torso(obs_shape: tuple[int, ...] | None) -> str:
    """``"mlp"`` for vectors (or an unknown shape), ``"nature"`` for ``[H, W, C]`` frames of side
    ``>= 36``, ``"minatar"`` for smaller grids."""
    if obs_shape is None or len(obs_shape) != 3:
        return "mlp"
    return "nature" if min(obs_shape[:2]) >= NATURE_MIN_SIDE else "minatar"


def make_network(cfg: NetworkConfig, num_actions: int, obs_shape: tuple[int, ...] | None = None) -> QNetwork:
    """The Q-network that ``cfg`` describes for ``num_actions`` actions; ``torso="auto"`` picks
    it from ``obs_shape`` (``pick_torso``)."""
    kind = pick_torso(obs_shape) if cfg.torso == "auto" else cfg.torso
    torso: nn.Module
    if kind == "mlp":
        torso = MLP(cfg.hidden_sizes, cfg.activation)
    else:
        if obs_shape is not None and len(obs_shape) != 3:
            raise ValueError(f"torso={kind!r} needs [H, W, C] observations; got shape {obs_shape}.")
        torso = MinAtarCNN() if kind == "minatar" else NatureCNN()
    head_type = DuelingHead if cfg.dueling else QHead
    return QNetwork(torso=torso, head=head_type(num_actions))
