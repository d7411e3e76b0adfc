"""Q-values on the host, in numpy: the acting path of the step cycle for networks that declare a
numpy forward.

At batch 1 a jitted call of a small network pays XLA's per-kernel latency for every tiny layer
plus a round trip to fetch its result, while the same numpy matmuls cost a fraction of that with
no round trip at all. So where every module of a network has a numpy forward (``numpy_forward``)
the loop acts in numpy on a host copy of the acting parameters, made once per update (they are
one update old, so copying them never waits for the update in flight); other networks (CNNs)
act on device.

``numpy_forward(module)`` returns ``bind(params) -> (x -> y)``, where ``params`` is the module's
flax parameter subtree with a leading member axis ``S`` (``[S, *shape]``; vectors as ``[S, 1, n]``,
to broadcast over the batch) and ``x [S, N, ...]``; or ``None`` where the module has none. Binding
once per update leaves the per-step call with the matmuls alone (no lookups). MLP torsos,
``QHead``, ``DuelingHead`` and ``QNetwork`` have one; a new torso or head declares one with
``@register_numpy_forward(MyHead)``, a builder ``module -> bind | None``. It must equal the flax
module up to float32 rounding. The registry matches the exact type, not its bases: a
subclass that changes ``__call__`` must not act with its parent's arithmetic.

``HostQ(network, params_tree, example_obs)`` reads where each leaf sits in the flat ``[P]``
parameter vector once, from the agent's own ``params_tree`` (``Agent.params_tree``) applied to the
positions ``0 .. P-1``; ``bind(params [S, P])`` slices every member's leaves out of it, and
``__call__(obs [S, N, *obs_shape])`` returns ``Q [S, N, A]`` float32.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import flax.linen as nn
import jax
import numpy as np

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


def dense(layer: dict) -> Callable:
    """``x -> x @ kernel + bias`` of a flax ``Dense`` subtree ``{kernel [S, in, out], bias [S, 1, out]}``."""
    kernel, bias = layer["kernel"], layer["bias"]
    return lambda x: np.matmul(x, kernel) + bias


NUMPY_FORWARDS: dict[type, Callable] = {}  # module type -> builder (module -> bind | None)


def register_numpy_forward(module_type: type) -> Callable:
    """Declare the numpy forward of ``module_type``: decorates a builder ``module -> bind | None``
    (``None`` where an instance has none, e.g. an unknown activation), where ``bind(params) ->
    forward`` and ``forward(x [S, N, ...]) -> y`` (see the module docstring)."""

    def register(builder: Callable) -> Callable:
        NUMPY_FORWARDS[module_type] = builder
        return builder

    return register


def numpy_forward(module: nn.Module) -> Callable | None:
    """``bind(params) -> forward`` of ``module`` (see the module docstring), or ``None``: none
    is registered for its type."""
    builder = NUMPY_FORWARDS.get(type(module))
    return None if builder is None else builder(module)


@register_numpy_forward(MLP)
def _mlp(module: MLP):
    activation = ACTIVATIONS.get(module.activation)
    if activation is None:
        return None
    names = [f"Dense_{i}" for i in range(len(module.hidden_sizes))]

    def bind(params):
        layers = [dense(params[name]) for name in names]

        def forward(x):
            x = x.reshape(*x.shape[:2], -1)
            for layer in layers:
                x = activation(layer(x))
            return x

        return forward

    return bind


@register_numpy_forward(QHead)
def _q_head(module: QHead):
    return lambda params: dense(params["Dense_0"])


@register_numpy_forward(DuelingHead)
def _dueling_head(module: DuelingHead):
    def bind(params):
        value, advantage_of = dense(params["value"]), dense(params["advantage"])

        def forward(features):
            advantage = advantage_of(features)
            return value(features) + advantage - advantage.mean(axis=-1, keepdims=True)

        return forward

    return bind


@register_numpy_forward(QNetwork)
def _q_network(module: QNetwork):
    torso_of, head_of = numpy_forward(module.torso), numpy_forward(module.head)
    if torso_of is None or head_of is None:
        return None

    def bind(params):
        torso, head = torso_of(params["torso"]), head_of(params["head"])

        def forward(obs):
            """``jaxdqn.networks.scale_inputs``, then the torso and the head."""
            x = np.asarray(obs, np.float32)
            if obs.dtype == np.uint8:
                x = x / np.float32(255.0)
            return head(torso(x))

        return forward

    return bind


def supports(network: nn.Module) -> bool:
    """Whether ``HostQ`` can evaluate ``network``: every module of it has a numpy forward."""
    return numpy_forward(network) is not None


class HostQ:
    """Numpy ``Q(obs)`` for the members' acting parameters; see the module docstring."""

    def __init__(self, network: nn.Module, params_tree: Callable, example_obs: np.ndarray):
        forward = numpy_forward(network)
        if forward is None:
            parts = {name: type(getattr(network, name, None)).__name__ for name in ("torso", "head")}
            raise ValueError(
                f"network with {parts}: host acting needs a numpy forward for each of its modules "
                f"(jaxdqn.host_acting: MLP torsos with an activation in {sorted(ACTIVATIONS)}, QHead, "
                "DuelingHead; declare one for another module with register_numpy_forward); other networks "
                "act on device."
            )
        self.bind_forward = forward
        shapes = param_shapes(network, jax.ShapeDtypeStruct((1, *example_obs.shape), example_obs.dtype))
        self.num_params = sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(shapes))
        positions = params_tree(np.arange(self.num_params, dtype=np.int64), example_obs[None])  # each leaf's indices
        self.layout: dict[tuple[str, ...], tuple[int, tuple[int, ...]]] = {  # path -> (offset, shape)
            tuple(key.key for key in path): (int(np.asarray(leaf).flat[0]), leaf.shape)
            for path, leaf in jax.tree_util.tree_flatten_with_path(positions)[0]
        }
        self.forward: Callable = self.unbound  # obs -> Q, bound to the parameters by bind

    def bind(self, params: np.ndarray) -> None:
        """Act with ``params [S, P]`` from now on (each leaf copied out contiguous)."""
        if params.ndim != 2 or params.shape[1] != self.num_params:
            raise ValueError(f"params of shape {params.shape} do not match [S, {self.num_params}].")
        num_members = params.shape[0]
        tree: dict = {}
        for path, (offset, shape) in self.layout.items():
            leaf = np.ascontiguousarray(params[:, offset : offset + math.prod(shape)])
            node = tree
            for key in path[:-1]:
                node = node.setdefault(key, {})
            node[path[-1]] = leaf.reshape(num_members, *(shape if len(shape) > 1 else (1, *shape)))
        self.forward = self.bind_forward(tree["params"])

    @staticmethod
    def unbound(obs: np.ndarray) -> np.ndarray:
        raise RuntimeError("HostQ has no parameters yet: call bind(params [S, P]) first.")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``obs [S, N, *obs_shape] -> Q [S, N, A]`` float32."""
        return self.forward(obs)
