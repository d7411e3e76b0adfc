"""Q-values of MLP networks on the host, in numpy: the acting path of the step cycle for vectors.

At batch 1 a jitted call of a small MLP pays XLA's per-kernel latency for every tiny layer
plus a round trip to fetch its result, while the same numpy matmuls cost a fraction of that
with no round trip at all. So for ``QNetwork(MLP, QHead | DuelingHead)`` the loop acts
in numpy on a host copy of the acting parameters, made once per update (they are one update old,
so copying them never waits for the update in flight); other networks (CNNs) act on device.

``HostQ(network, params_tree, example_obs)`` reads where each layer sits in the flat ``[P]``
parameter vector once, from the agent's own ``params_tree`` (``Agent.params_tree``) applied to
the positions ``0 .. P-1``; ``bind(params [S, P])`` slices every member's layers out of it,
``__call__(obs [S, N, *obs_shape])`` returns ``Q [S, N, A]`` float32, equal to ``network.apply``
up to float32 rounding, and ``greedy`` its argmax actions.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import flax.linen as nn
import jax
import numpy as np

from jaxdqn import policy
from jaxdqn.networks import MLP, DuelingHead, QHead, QNetwork, param_shapes


def _gelu(x):
    """``flax.linen.gelu`` (tanh approximation)."""
    return 0.5 * x * (1.0 + np.tanh(np.float32(math.sqrt(2.0 / math.pi)) * (x + np.float32(0.044715) * x**3)))


ZERO = np.float32(0.0)

ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "relu": lambda x: np.maximum(x, ZERO),
    "tanh": np.tanh,
    "gelu": _gelu,
    "silu": lambda x: x / (np.float32(1.0) + np.exp(-x)),
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, ZERO))),
}


def supports(network) -> bool:
    """Whether ``HostQ`` can evaluate ``network``: an MLP torso with a known activation and a
    linear or dueling head."""
    return (
        isinstance(network, QNetwork)
        and isinstance(network.torso, MLP)
        and network.torso.activation in ACTIVATIONS
        and isinstance(network.head, QHead | DuelingHead)
    )


class HostQ:
    """Numpy ``Q(obs)`` for the members' acting parameters; see the module docstring."""

    def __init__(self, network: nn.Module, params_tree: Callable, example_obs: np.ndarray):
        if not supports(network):
            parts = {name: type(getattr(network, name, None)).__name__ for name in ("torso", "head")}
            raise ValueError(
                f"network with {parts}: host acting needs an MLP torso (activation one of {sorted(ACTIVATIONS)}) "
                "with a QHead or DuelingHead; other networks act on device."
            )
        shapes = param_shapes(network, jax.ShapeDtypeStruct((1, *example_obs.shape), example_obs.dtype))
        self.num_params = sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(shapes))
        positions = params_tree(np.arange(self.num_params, dtype=np.int64), example_obs[None])  # each leaf's indices
        self.layout: dict[tuple[str, ...], tuple[int, tuple[int, ...]]] = {  # path -> (offset, shape)
            tuple(key.key for key in path): (int(np.asarray(leaf).flat[0]), leaf.shape)
            for path, leaf in jax.tree_util.tree_flatten_with_path(positions)[0]
        }
        self.depth = len(network.torso.hidden_sizes)
        self.activation = ACTIVATIONS[network.torso.activation]
        self.dueling = isinstance(network.head, DuelingHead)
        self.torso: list[tuple[np.ndarray, np.ndarray]] = []  # (kernel, bias) per layer, from bind
        self.head: list[tuple[np.ndarray, np.ndarray]] = []  # [value, advantage] or [Dense_0]

    def bind(self, params: np.ndarray) -> None:
        """Act with ``params [S, P]`` from now on (each layer copied out contiguous)."""
        if params.ndim != 2 or params.shape[1] != self.num_params:
            raise ValueError(f"params of shape {params.shape} do not match [S, {self.num_params}].")
        num_members = params.shape[0]
        layers = {  # kernels [S, in, out]; biases [S, 1, out], broadcast over the batch
            path: np.ascontiguousarray(params[:, offset : offset + math.prod(shape)]).reshape(
                num_members, *(shape if len(shape) > 1 else (1, *shape))
            )
            for path, (offset, shape) in self.layout.items()
        }

        def dense(*path: str) -> tuple[np.ndarray, np.ndarray]:
            return layers[("params", *path, "kernel")], layers[("params", *path, "bias")]

        self.torso = [dense("torso", f"Dense_{i}") for i in range(self.depth)]
        self.head = [dense("head", "value"), dense("head", "advantage")] if self.dueling else [dense("head", "Dense_0")]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``obs [S, N, *obs_shape] -> Q [S, N, A]`` float32 (inputs scaled as
        ``jaxdqn.networks.scale_inputs`` does)."""
        x = np.asarray(obs.reshape(*obs.shape[:2], -1), np.float32)
        if obs.dtype == np.uint8:
            x = x / np.float32(255.0)
        for kernel, bias in self.torso:
            x = self.activation(np.matmul(x, kernel) + bias)
        if not self.dueling:
            ((kernel, bias),) = self.head
            return np.matmul(x, kernel) + bias
        (value_kernel, value_bias), (kernel, bias) = self.head
        advantage = np.matmul(x, kernel) + bias
        return np.matmul(x, value_kernel) + value_bias + advantage - advantage.mean(axis=-1, keepdims=True)

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        """``[S, N]`` int32 greedy actions for ``obs [S, N, ...]`` (the exploring ones come from
        ``jaxdqn.host.loop.ExplorationBlock``)."""
        return policy.greedy_actions(self(obs), xp=np)
