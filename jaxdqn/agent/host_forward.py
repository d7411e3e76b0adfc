"""Q-values on the host, in numpy: the acting path of the step cycle for networks that declare a
numpy forward.

At batch 1 a jitted call of a small network pays XLA's per-kernel latency for every tiny layer
plus a round trip to fetch its result, while the same numpy matmuls cost a fraction of that with
no round trip at all. So where every module of a network has a numpy forward (``numpy_forward``)
the loop acts in numpy on a host copy of the acting parameters, made once per update (they are
one update old, so copying them never waits for the update in flight); other networks (the
Nature CNN, whose frames make numpy's forward slower than the jitted one) act on device.

``numpy_forward(module)`` returns ``bind(params) -> forward``, where ``params`` is the module's
flax parameter subtree with a leading member axis ``S`` (``[S, *shape]``; vectors as ``[S, 1, n]``,
to broadcast over the batch), and ``forward(x [S, N, ...], noise) -> y``, where ``noise`` is the
module's subtree of the ``"noise"`` collection of noisy layers (leaves ``[S, N, n]``: one draw per
row), passed only to a module with noisy layers, so ``forward(x)`` serves a module without;
``numpy_forward`` gives ``None`` where the module has none. Binding once per update leaves the
per-step call with the matmuls alone (no lookups). MLP torsos, the MinAtar CNN (its convolution
as one matmul over shifted views, ``conv_valid``), ``QHead``, ``DuelingHead``, ``CategoricalHead``
and ``QNetwork`` have one (``dense`` reads their ``Dense`` and ``NoisyDense`` layers); a new torso
or head declares one with ``@register_numpy_forward(MyHead)``, a builder ``module -> bind |
None``. It must equal the flax module up to float32 rounding. The registry
matches the exact type, not its bases: a subclass that changes ``__call__`` must not act with its
parent's arithmetic.

``HostQ(network, example_obs, noise_tree=None)``: ``bind(params)`` takes the members' parameter
tree (``{"params": ...}``, leaves ``[S, *shape]``, numpy, or a ``Packed`` of it, whose leaves are
views of its vectors) as it is, and ``__call__(obs [S, N,
*obs_shape], noise [S, N, D] | None)`` returns ``Q [S, N, A]`` float32 (``noise_tree``,
``QFunction.noise_tree``, reads where each layer's factors sit in a noisy network's flat noise).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, cast

import flax.linen as nn
import jax
import numpy as np

from jaxdqn.agent.networks import (
    MLP,
    CategoricalHead,
    DuelingHead,
    MinAtarCNN,
    QHead,
    QNetwork,
    dueling,
    expected_q,
    noise_shapes,
    param_shapes,
    shifted_views,
    tree_size,
)
from jaxdqn.agent.packing import Packed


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
    """``(x, noise) -> x @ kernel + bias`` of a flax ``Dense`` subtree ``{kernel [S, in, out],
    bias [S, 1, out]}``, or of a ``NoisyDense`` subtree (``noisy_dense``)."""
    if "mu_kernel" in layer:
        return noisy_dense(layer)
    kernel, bias = layer["kernel"], layer["bias"]
    return lambda x, noise=None: np.matmul(x, kernel) + bias


def noisy_dense(layer: dict) -> Callable:
    """``NoisyDense``'s arithmetic: ``x @ mu_W + mu_b + ((x * f_in) @ sigma_W + sigma_b) * f_out``
    with ``noise = {f_in [S, N, in], f_out [S, N, out]}``; ``None``: the mean weights."""
    mu_kernel, mu_bias = layer["mu_kernel"], layer["mu_bias"]
    sigma_kernel, sigma_bias = layer["sigma_kernel"], layer["sigma_bias"]

    def forward(x, noise=None):
        y = np.matmul(x, mu_kernel) + mu_bias
        if noise is None:
            return y
        return y + (np.matmul(x * noise["f_in"], sigma_kernel) + sigma_bias) * noise["f_out"]

    return forward


def part(noise: dict | None, name: str) -> dict | None:
    """The ``name`` subtree of a noise collection (``None`` stays ``None``)."""
    return None if noise is None else noise[name]


def call(forward: Callable, x, noise: dict | None):
    """``forward(x)`` without noise (so a forward of one argument serves a network without noisy
    layers), else ``forward(x, noise)``."""
    return forward(x) if noise is None else forward(x, noise)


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
        layers = [(name, dense(params[name])) for name in names]

        def forward(x, noise=None):
            x = x.reshape(*x.shape[:2], -1)
            if noise is None:  # the per-step path of most networks: no lookups
                for _, layer in layers:
                    x = activation(layer(x))
                return x
            for name, layer in layers:
                x = activation(layer(x, noise[name]))
            return x

        return forward

    return bind


def conv_valid(layer: dict) -> Callable:
    """``x [S, N, H, W, C] -> [S, N, H-k+1, W-k+1, F]``: a flax ``Conv`` subtree ``{kernel [S, k,
    k, C, F], bias [S, 1, F]}`` at stride 1, VALID, as ``ShiftedViewConv`` computes it: one
    matmul per member over the ``k * k`` shifted views of ``x`` (``shifted_views``)."""
    kernel, bias = layer["kernel"], layer["bias"]
    size, features = kernel.shape[1], kernel.shape[-1]
    rows = kernel.reshape(kernel.shape[0], -1, features)  # [S, k * k * C, F]

    def forward(x):
        patches = shifted_views(x, size, np)  # [S, N, H', W', k * k * C]
        out = np.matmul(patches.reshape(patches.shape[0], -1, patches.shape[-1]), rows) + bias
        return out.reshape(*patches.shape[:-1], features)

    return forward


@register_numpy_forward(MinAtarCNN)
def _minatar_cnn(module: MinAtarCNN):
    def bind(params):
        conv, layer = conv_valid(params["Conv_0"]), dense(params["Dense_0"])

        def forward(x, noise=None):
            h = np.maximum(conv(x), ZERO)
            return np.maximum(layer(h.reshape(*h.shape[:2], -1), part(noise, "Dense_0")), ZERO)

        return forward

    return bind


@register_numpy_forward(QHead)
def _q_head(module: QHead):
    def bind(params):
        layer = dense(params["Dense_0"])
        return lambda features, noise=None: layer(features, part(noise, "Dense_0"))

    return bind


@register_numpy_forward(DuelingHead)
def _dueling_head(module: DuelingHead):
    def bind(params):
        value, advantage = dense(params["value"]), dense(params["advantage"])

        def forward(features, noise=None):
            return dueling(value(features, part(noise, "value")), advantage(features, part(noise, "advantage")), -1)

        return forward

    return bind


@register_numpy_forward(CategoricalHead)
def _categorical_head(module: CategoricalHead):
    support, atoms, num_actions = module.support, module.num_atoms, module.num_actions

    def bind(params):
        names = ("value", "advantage") if module.dueling else ("Dense_0",)
        layers = {name: dense(params[name]) for name in names}

        def forward(features, noise=None):
            shape = (*features.shape[:-1], num_actions, atoms)
            if module.dueling:
                value = layers["value"](features, part(noise, "value"))[..., None, :]
                logits = dueling(value, layers["advantage"](features, part(noise, "advantage")).reshape(shape), -2)
            else:
                logits = layers["Dense_0"](features, part(noise, "Dense_0")).reshape(shape)
            return expected_q(logits, support, np)

        return forward

    return bind


@register_numpy_forward(QNetwork)
def _q_network(module: QNetwork):
    torso_of, head_of = numpy_forward(module.torso), numpy_forward(module.head)
    if torso_of is None or head_of is None:
        return None

    one_hot = np.eye(module.num_states, dtype=np.float32) if module.num_states else None

    def bind(params):
        torso, head = torso_of(params["torso"]), head_of(params["head"])

        def forward(obs, noise=None):
            """``jaxdqn.agent.networks.scale_inputs``, then the torso and the head."""
            if one_hot is not None:
                x = one_hot[obs]
            else:
                x = np.asarray(obs, np.float32)
            if obs.dtype == np.uint8:
                x = x / np.float32(255.0)
            if noise is None:
                return head(torso(x))
            return call(head, call(torso, x, noise.get("torso")), noise.get("head"))

        return forward

    return bind


def leaf_layout(positions) -> dict[tuple[str, ...], tuple[int, tuple[int, ...]]]:
    """``path -> (offset, shape)`` of each leaf of a flat layout applied to the positions ``0 .. P-1``
    (its leaves are consecutive slices of them, so each leaf's first entry is its offset)."""
    return {
        tuple(key.key for key in path): (int(np.asarray(leaf).flat[0]), leaf.shape)
        for path, leaf in jax.tree_util.tree_flatten_with_path(positions)[0]
    }


def nest(leaves: dict[tuple[str, ...], np.ndarray]) -> dict:
    """The nested dict of ``{path: leaf}``."""
    tree: dict = {}
    for path, leaf in leaves.items():
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = leaf
    return tree


def member_blocks(params) -> list[tuple[slice, Any]]:
    """``params`` (a tree or ``Packed``, leaves ``[S, *shape]``) in numpy as ``[(members, tree)]``:
    one block per slice of the member axis that a device holds, each leaf a read-only view of
    that device's buffer, so nothing is copied (members sharded over devices stay in their
    shards); one block ``slice(0, S)`` for arrays on one device, or numpy leaves as they are.
    Every leaf must split the member axis alike."""
    leaves, treedef = jax.tree.flatten(params)
    size = leaves[0].shape[0]
    if not all(isinstance(leaf, jax.Array) for leaf in leaves):
        return [(slice(0, size), params)]
    if all(isinstance(leaf.sharding, jax.sharding.SingleDeviceSharding) for leaf in leaves):
        return [(slice(0, size), jax.tree.unflatten(treedef, [np.asarray(leaf) for leaf in leaves]))]
    per_leaf = []
    for leaf in leaves:
        views: dict[tuple[int, int], np.ndarray] = {}
        for shard in leaf.addressable_shards:  # a block held by several devices is read from the first
            views.setdefault(shard.index[0].indices(size)[:2], np.asarray(shard.data))
        per_leaf.append(views)
    ranges = sorted(per_leaf[0])
    if any(sorted(views) != ranges for views in per_leaf):
        raise ValueError(f"the parameters' leaves split the member axis differently: {[sorted(v) for v in per_leaf]}.")
    return [
        (slice(*members), jax.tree.unflatten(treedef, [views[members] for views in per_leaf])) for members in ranges
    ]


def supports(network: nn.Module) -> bool:
    """Whether ``HostQ`` can evaluate ``network``: every module of it has a numpy forward."""
    return numpy_forward(network) is not None


class HostQ:
    """Numpy ``Q(obs)`` for the members' acting parameters; see the module docstring."""

    def __init__(self, network: nn.Module, example_obs: np.ndarray, noise_tree: Callable | None = None):
        forward = numpy_forward(network)
        if forward is None:
            parts = {name: type(getattr(network, name, None)).__name__ for name in ("torso", "head")}
            raise ValueError(
                f"network with {parts}: host acting needs a numpy forward for each of its modules "
                f"(jaxdqn.agent.host_forward: MLP torsos with an activation in {sorted(ACTIVATIONS)}, the MinAtar CNN, "
                "QHead, DuelingHead, CategoricalHead; declare one for another module with register_numpy_forward); "
                "other networks act on device."
            )
        self.bind_forward = forward
        example = jax.ShapeDtypeStruct((1, *example_obs.shape), example_obs.dtype)
        shapes = param_shapes(network, example)
        self.treedef: Any = jax.tree.structure(shapes)
        self.shapes = [leaf.shape for leaf in jax.tree.leaves(shapes)]
        # path -> (offset, shape) of each noise factor, read off the flat layout applied to 0 .. D-1
        num_noise = tree_size(noise_shapes(network, example))
        self.noise_layout = (
            leaf_layout(noise_tree(np.arange(num_noise, dtype=np.int64), example_obs[None]))
            if noise_tree is not None and num_noise
            else {}
        )
        self.blocks: list[tuple[slice, Callable]] = []  # (members, forward of their parameters), by bind

    def bind(self, params) -> None:
        """Act with ``params`` (the members' tree or its ``Packed``, leaves ``[S, *shape]``: jax
        arrays, sharded over devices or not, or numpy) from now on. Each device's block of
        members is bound as it lies (``member_blocks``; vectors viewed as ``[S, 1, n]``), so
        binding copies nothing: ``params`` must not change while bound (the loop binds
        parameters that no program donates)."""
        self.blocks = [(members, self.bind_forward(self.views(tree))) for members, tree in member_blocks(params)]

    def views(self, params) -> dict:
        """The ``"params"`` subtree of one block's parameters, checked against the network's."""
        params = params.unpack() if isinstance(params, Packed) else params
        leaves, treedef = cast(tuple[list, Any], jax.tree.flatten(params))
        if (
            treedef != self.treedef
            or [leaf.shape[1:] for leaf in leaves] != self.shapes
            or len({leaf.shape[0] for leaf in leaves}) != 1
        ):
            got = jax.tree.map(lambda leaf: leaf.shape, params)
            expected = jax.tree.unflatten(self.treedef, self.shapes)
            raise ValueError(f"params of shapes {got} do not match the network's {expected} (each leaf [S, *shape]).")
        return jax.tree.unflatten(treedef, [leaf[:, None] if leaf.ndim == 2 else leaf for leaf in leaves])["params"]

    def forward(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """``obs [S, N, *obs_shape]``, ``noise [S, N, D]`` (a noisy network's noise factors, one
        draw per row, each layer's a view of it; ``None``: the mean weights) ``-> Q [S, N, A]``
        float32, each block of members by its own bound forward."""
        if not self.blocks:
            raise RuntimeError("HostQ has no parameters yet: call bind(params) first.")
        if len(self.blocks) == 1:
            return self.block_forward(self.blocks[0][1], obs, noise)
        return np.concatenate(
            [self.block_forward(bound, obs[m], None if noise is None else noise[m]) for m, bound in self.blocks]
        )

    def block_forward(self, bound: Callable, obs: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        if noise is None or not self.noise_layout:
            return bound(obs)
        views = {path: noise[..., offset : offset + shape[0]] for path, (offset, shape) in self.noise_layout.items()}
        return bound(obs, nest(views))

    __call__ = forward
