"""Q-networks in flax.linen: a torso that embeds observations and a head that reads out Q.

``QNetwork(torso, head)`` maps ``[B, *obs_shape] -> [B, A]``. Heads only see the torso's
features, so a new head is a new module passed to ``QNetwork``; the agent and the loop never
change. Torsos: an MLP for vectors, the MinAtar CNN for small grids and the Nature CNN for frames,
picked from the observation shape unless ``make_network(torso=)`` names one. Inputs are scaled on
device: uint8 frames to [0, 1] (``/ 255``), bool grids to 0/1, floats as they are, so the replay
keeps the compact dtype.

Heads: ``QHead`` (linear), ``DuelingHead`` (Wang et al. 2016) and ``CategoricalHead`` (C51,
Bellemare et al. 2017: logits ``[B, A, N]`` over a fixed support of ``N`` atoms, read out as their
expected value, so ``__call__`` is Q for every head and acting never knows the difference; the
logits come from ``QNetwork.logits``).

Noisy nets (Fortunato et al. 2018): with ``noisy_sigma0`` set, every fully connected layer of the
torso and the head is a ``NoisyDense`` (convolutions stay plain, as in Rainbow). Its noise is not
drawn inside the module but read from the ``"noise"`` variable collection, so the acting path can
draw it in blocks and the host can apply the same noise in numpy; without that collection a noisy
layer uses its mean weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def relu(x):
    """``max(x, 0)`` written as a select: the values and gradient of ``flax.linen.relu`` (0 at 0),
    NaN passed on. XLA:CPU's YNN fusions take a select as it is but materialise ``max``'s
    broadcast zero (a ``[B, width]`` array per layer), so a many-seed update is cheaper this
    way."""
    return jnp.where(x <= 0, jnp.zeros_like(x), x)


def activation(name: str):
    """The activation called ``name`` in ``flax.linen`` (``relu``: this module's ``relu``)."""
    return relu if name == "relu" else getattr(nn, name)


def scale_noise(eps, xp=jnp):
    """Fortunato et al.'s ``f(x) = sign(x) sqrt(|x|)``, applied to standard normal noise."""
    return xp.sign(eps) * xp.sqrt(xp.abs(eps))


def noise_factors(key, shape):
    """``f(eps)`` of standard normals ``eps`` of ``shape``: the factorised noise that
    ``NoisyDense`` reads (drawn in bulk, so a forward pass applies it without transforming it)."""
    return scale_noise(jax.random.normal(key, shape))


@jax.custom_vjp
def matmul(x, kernel):
    """``x [..., n] @ kernel [n, m]``, whose kernel gradient is computed as ``x^T g``, so it
    comes out in the kernel's own ``[n, m]`` layout. JAX's rule computes ``g^T x`` and transposes
    it, and XLA:CPU then reads that transpose strided in each pass of the optimiser over the
    kernel (three for RMSProp)."""
    return x @ kernel


def _matmul_forward(x, kernel):
    return x @ kernel, (x, kernel)


def _matmul_backward(residuals, g):
    x, kernel = residuals
    rows_in, rows_out = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])  # every leading axis summed
    return g @ kernel.T, jnp.einsum("bn,bm->nm", rows_in, rows_out)


matmul.defvjp(_matmul_forward, _matmul_backward)


class Dense(nn.Module):
    """``flax.linen.Dense`` (its parameters, initialisers and arithmetic: ``x @ kernel + bias``)
    over ``matmul``, for its kernel gradient's layout."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return matmul(x, kernel) + bias


class NoisyDense(nn.Module):
    """A linear layer with factorised Gaussian noise (Fortunato et al. 2018):
    ``y = x @ (mu_W + sigma_W * outer(f_in, f_out)) + mu_b + sigma_b * f_out``, with
    ``f_in = f(eps_in)``, ``f_out = f(eps_out)`` for standard normals ``eps`` and ``f(x) = sign(x)
    sqrt(|x|)``.

    Init for fan-in ``p``: ``mu ~ U[-1/sqrt(p), 1/sqrt(p)]``, ``sigma = sigma0 / sqrt(p)``. The
    factors ``f_in [..., p]``, ``f_out [..., features]`` are read from the ``"noise"`` collection
    (``noise_factors`` draws them); a leading batch axis gives each row its own draw. One draw
    for every row (an update's) forms the noisy weights and makes one matmul: the pass that forms
    them costs a fraction of a second matmul over a batch of rows. A draw per row (acting, one
    per env) is applied as ``((x * f_in) @ sigma_W + sigma_b) * f_out``, which forms no matrix
    per row. Without a ``"noise"`` collection the layer is ``x @ mu_W + mu_b`` (the mean weights).
    """

    features: int
    sigma0: float = 0.5

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        bound = 1.0 / math.sqrt(fan_in)
        mu = lambda key, shape: jax.random.uniform(key, shape, jnp.float32, -bound, bound)
        sigma = nn.initializers.constant(self.sigma0 / math.sqrt(fan_in))
        mu_kernel = self.param("mu_kernel", mu, (fan_in, self.features))
        mu_bias = self.param("mu_bias", mu, (self.features,))
        sigma_kernel = self.param("sigma_kernel", sigma, (fan_in, self.features))
        sigma_bias = self.param("sigma_bias", sigma, (self.features,))
        if not (self.is_initializing() or self.has_variable("noise", "f_in")):
            return matmul(x, mu_kernel) + mu_bias
        f_in = self.variable("noise", "f_in", jnp.zeros, (fan_in,), jnp.float32).value
        f_out = self.variable("noise", "f_out", jnp.zeros, (self.features,), jnp.float32).value
        if f_in.ndim == 1:  # one draw for every row
            return matmul(x, mu_kernel + sigma_kernel * (f_in[:, None] * f_out)) + (mu_bias + sigma_bias * f_out)
        return matmul(x, mu_kernel) + mu_bias + (matmul(x * f_in, sigma_kernel) + sigma_bias) * f_out


def dense(features: int, noisy_sigma0: float | None, name: str) -> nn.Module:
    """``Dense(features)`` (``nn.Dense``'s), or a ``NoisyDense`` with ``noisy_sigma0``, called
    ``name``."""
    if noisy_sigma0 is None:
        return Dense(features, name=name)
    return NoisyDense(features, noisy_sigma0, name=name)


class MLP(nn.Module):
    """Flatten ``[B, ...] -> [B, D]``, then Dense + activation per hidden size (``NoisyDense``
    with ``noisy_sigma0``)."""

    hidden_sizes: Sequence[int]
    activation: str = "relu"
    noisy_sigma0: float | None = None

    @nn.compact
    def __call__(self, x):
        act = activation(self.activation)
        x = x.reshape((x.shape[0], -1))
        for i, width in enumerate(self.hidden_sizes):
            x = act(dense(width, self.noisy_sigma0, f"Dense_{i}")(x))
        return x


def shifted_views(x, size: int, xp=jnp):
    """The ``size x size`` patches of ``x [..., H, W, C]`` as ``[..., H - size + 1, W - size + 1,
    size * size * C]``: the shifted views ``x[..., i:, j:, :]`` side by side, so patch entry
    ``(i, j, c)`` sits at ``(i * size + j) * C + c``, the order of a flax ``Conv`` kernel's
    ``(size, size, C)`` axes flattened. Numpy (``xp=np``, host acting) and jnp share it."""
    out_h, out_w = x.shape[-3] - size + 1, x.shape[-2] - size + 1
    return xp.concatenate([x[..., i : i + out_h, j : j + out_w, :] for i in range(size) for j in range(size)], -1)


class ShiftedViewConv(nn.Module):
    """``nn.Conv(features, (size, size), strides=1, padding="VALID")`` as one matmul over the
    shifted views of its input (im2col, ``shifted_views``): ``[B, H, W, C] -> [B, H - size + 1,
    W - size + 1, features]``. Its parameters are ``nn.Conv``'s (``kernel [size, size, C,
    features]``, ``bias [features]``, the same initialisers, so the same draws under the same
    name) and so is its output, up to float rounding. On CPU, XLA's own convolution of MinAtar's
    small frames costs more than this matmul once several members are vmapped (measured in
    ``benchmarks/RESULTS.md``), and about the same for one."""

    features: int
    size: int

    @nn.compact
    def __call__(self, x):
        kernel_shape = (self.size, self.size, x.shape[-1], self.features)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), kernel_shape)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return shifted_views(x, self.size) @ kernel.reshape(-1, self.features) + bias


class MinAtarCNN(nn.Module):
    """The MinAtar DQN torso (Young & Tian 2019): Conv 16 3x3 stride 1 (VALID) + ReLU, flatten,
    Dense 128 + ReLU. ``[B, 10, 10, C] -> [B, 128]``. The convolution is ``ShiftedViewConv``
    (``nn.Conv``'s parameters and arithmetic, lowered as one matmul)."""

    noisy_sigma0: float | None = None

    @nn.compact
    def __call__(self, x):
        x = relu(ShiftedViewConv(16, 3, name="Conv_0")(x))
        return relu(dense(128, self.noisy_sigma0, "Dense_0")(x.reshape((x.shape[0], -1))))


class NatureCNN(nn.Module):
    """The Nature DQN torso (Mnih et al. 2015): Conv 32 8x8/4, 64 4x4/2, 64 3x3/1 (VALID, ReLU),
    flatten, Dense 512 + ReLU. ``[B, 84, 84, C] -> [B, 512]`` (channels last)."""

    noisy_sigma0: float | None = None

    @nn.compact
    def __call__(self, x):
        for features, kernel, stride in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):
            x = relu(nn.Conv(features, (kernel, kernel), strides=stride, padding="VALID")(x))
        return relu(dense(512, self.noisy_sigma0, "Dense_0")(x.reshape((x.shape[0], -1))))


class QHead(nn.Module):
    """Linear read-out: features ``[B, F] -> Q [B, A]``."""

    num_actions: int
    noisy_sigma0: float | None = None

    @nn.compact
    def __call__(self, features):
        return dense(self.num_actions, self.noisy_sigma0, "Dense_0")(features)


def dueling(value, advantage, axis: int = -1):
    """``V + A - mean A`` over the actions' ``axis`` (Wang et al. 2016); numpy or jnp arrays, so
    the flax heads and their numpy forwards share it."""
    return value + advantage - advantage.mean(axis=axis, keepdims=True)


class DuelingHead(nn.Module):
    """Dueling read-out (Wang et al. 2016): ``Q = V + (A - mean_a A)``.

    ``V`` [B, 1] and ``A`` [B, A] are linear streams from the shared torso features, so the
    advantages entering Q have zero mean over actions for every state.
    """

    num_actions: int
    noisy_sigma0: float | None = None

    @nn.compact
    def __call__(self, features):
        value = dense(1, self.noisy_sigma0, "value")(features)
        advantage = dense(self.num_actions, self.noisy_sigma0, "advantage")(features)
        return dueling(value, advantage)


def categorical_support(v_min: float, v_max: float, num_atoms: int) -> np.ndarray:
    """``z [N]`` float32: ``num_atoms`` evenly spaced atoms from ``v_min`` to ``v_max`` (numpy, so
    the host's and the device's Q-values read the same atoms)."""
    return np.linspace(v_min, v_max, num_atoms, dtype=np.float32)


def expected_q(logits, support, xp=jnp):
    """``Q [..., A] = sum_i softmax(logits)[..., i] * z_i`` of ``logits [..., A, N]``, ``z [N]``."""
    shifted = logits - logits.max(axis=-1, keepdims=True)
    weights = xp.exp(shifted)
    return (weights * support).sum(axis=-1) / weights.sum(axis=-1)


class CategoricalHead(nn.Module):
    """The C51 read-out (Bellemare et al. 2017): features ``[B, F] -> logits [B, A, N]`` over the
    support ``z = linspace(v_min, v_max, N)`` (``logits``), and ``Q [B, A]``, their expected values
    (``__call__``).

    With ``dueling`` the value/advantage split is over atoms, as in Rainbow:
    ``logits[a, i] = V[i] + A[a, i] - mean_a' A[a', i]``.
    """

    num_actions: int
    num_atoms: int = 51
    v_min: float = -10.0
    v_max: float = 10.0
    dueling: bool = False
    noisy_sigma0: float | None = None

    @property
    def support(self) -> np.ndarray:
        """``z [N]`` float32 (``categorical_support``)."""
        return categorical_support(self.v_min, self.v_max, self.num_atoms)

    @nn.compact
    def logits(self, features):
        """``[B, F] -> [B, A, N]``."""
        shape = (features.shape[0], self.num_actions, self.num_atoms)
        if not self.dueling:
            return dense(self.num_actions * self.num_atoms, self.noisy_sigma0, "Dense_0")(features).reshape(shape)
        value = dense(self.num_atoms, self.noisy_sigma0, "value")(features)[:, None, :]
        advantage = dense(self.num_actions * self.num_atoms, self.noisy_sigma0, "advantage")(features).reshape(shape)
        return dueling(value, advantage, axis=-2)

    def __call__(self, features):
        return expected_q(self.logits(features), self.support)


def scale_inputs(obs, num_states: int | None = None):
    """float32 network inputs: uint8 frames ``/ 255`` to [0, 1]; bool and float as they are; the
    integer states ``obs [B]`` of a ``Discrete`` space of ``num_states`` one-hot, ``[B, num_states]``."""
    if num_states:
        return jax.nn.one_hot(obs.astype(jnp.int32), num_states, dtype=jnp.float32)
    return obs.astype(jnp.float32) / 255.0 if obs.dtype == jnp.uint8 else obs.astype(jnp.float32)


class QNetwork(nn.Module):
    """``obs [B, *obs_shape]`` (scaled by ``scale_inputs``) ``-> Q [B, A]``. ``num_states``: the
    observations are states of a ``Discrete`` space, ``obs [B]`` int, one-hot encoded here, so
    the replay keeps one integer per row."""

    torso: nn.Module
    head: nn.Module
    num_states: int | None = None

    def __call__(self, obs):
        return self.head(self.torso(scale_inputs(obs, self.num_states)))

    def logits(self, obs):
        """``obs [B, *obs_shape] -> [B, A, N]``: the head's logits (a ``CategoricalHead``)."""
        return self.head.logits(self.torso(scale_inputs(obs, self.num_states)))


NATURE_MIN_SIDE = 36  # the smallest frame side the Nature CNN's VALID convolutions accept


def variable_shapes(network: nn.Module, obs: jax.ShapeDtypeStruct) -> dict:
    """The shapes of all of ``network``'s flax variables for observations like ``obs [N,
    *obs_shape]`` (traced only: nothing is computed or compiled)."""
    return jax.eval_shape(lambda x: network.init(jax.random.key(0), x), obs)


def param_shapes(network: nn.Module, obs: jax.ShapeDtypeStruct) -> dict:
    """``{"params": ...}``: the shapes of ``network``'s trainable parameters (``variable_shapes``)."""
    return {"params": variable_shapes(network, obs)["params"]}


def tree_size(shapes) -> int:
    """The number of elements of a tree of shapes."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(shapes))


def noise_shapes(network: nn.Module, obs: jax.ShapeDtypeStruct) -> dict:
    """The shapes of the ``"noise"`` collection of ``network``'s noisy layers (``{}``: none)."""
    return dict(variable_shapes(network, obs).get("noise", {}))


def pick_torso(obs_shape: tuple[int, ...] | None) -> str:
    """``"mlp"`` for vectors (or an unknown shape), ``"nature"`` for ``[H, W, C]`` frames of side
    ``>= 36``, ``"minatar"`` for smaller grids."""
    if obs_shape is None or len(obs_shape) != 3:
        return "mlp"
    return "nature" if min(obs_shape[:2]) >= NATURE_MIN_SIDE else "minatar"


def make_network(
    num_actions: int,
    *,
    obs_shape: tuple[int, ...] | None = None,
    num_states: int | None = None,
    torso: str = "auto",
    hidden_sizes: tuple[int, ...] = (120, 84),
    activation: str = "relu",
    dueling: bool = False,
    distributional: bool = False,
    num_atoms: int = 51,
    v_min: float = -10.0,
    v_max: float = 10.0,
    noisy: bool = False,
    noisy_sigma0: float = 0.5,
) -> QNetwork:
    """The Q-network for ``num_actions`` actions: the ``torso`` (``"mlp"`` of ``hidden_sizes`` and
    ``activation``, ``"minatar"``, ``"nature"``; ``"auto"`` picks it from ``obs_shape``,
    ``pick_torso``) and a Q, dueling or categorical head (``num_atoms`` on ``[v_min, v_max]``),
    every dense layer noisy with ``noisy`` (``noisy_sigma0``). ``num_states``: observations are
    the integer states of a ``Discrete`` space of that size, one-hot encoded by the network."""
    kind = pick_torso(obs_shape) if torso == "auto" else torso
    sigma0 = noisy_sigma0 if noisy else None
    body: nn.Module
    if kind == "mlp":
        body = MLP(tuple(hidden_sizes), activation, noisy_sigma0=sigma0)
    else:
        if obs_shape is not None and len(obs_shape) != 3:
            raise ValueError(f"torso={kind!r} needs [H, W, C] observations; got shape {obs_shape}.")
        body = MinAtarCNN(noisy_sigma0=sigma0) if kind == "minatar" else NatureCNN(noisy_sigma0=sigma0)
    head: nn.Module
    if distributional:
        head = CategoricalHead(num_actions, num_atoms, v_min, v_max, dueling, sigma0)
    else:
        head = (DuelingHead if dueling else QHead)(num_actions, noisy_sigma0=sigma0)
    return QNetwork(torso=body, head=head, num_states=num_states)
