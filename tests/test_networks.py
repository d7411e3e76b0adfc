import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdqn.agent.networks import MinAtarCNN, ShiftedViewConv, make_network, pick_torso, relu, scale_inputs
from jaxdqn.config import NetworkConfig


def test_mlp_sizes_and_activation():
    net = make_network(3, hidden_sizes=(7, 5), activation="tanh")
    params = net.init(jax.random.key(0), jnp.zeros((1, 4)))
    shapes = sorted(tuple(x.shape) for x in jax.tree.leaves(params))
    assert shapes == sorted([(4, 7), (7,), (7, 5), (5,), (5, 3), (3,)])
    q = net.apply(params, jnp.ones((10, 4)))
    assert q.shape == (10, 3)
    # tanh features are bounded, so |Q| <= sum |W_out| + |b_out|.
    features = net.apply(params, jnp.full((1, 4), 1e6), method=lambda m, x: m.torso(x))
    assert float(jnp.max(jnp.abs(features))) <= 1.0


def test_relu_has_flax_values_and_gradient_and_passes_nan():
    x = jnp.array([-2.0, -0.0, 0.0, 1e-30, 3.0, jnp.inf, -jnp.inf])
    np.testing.assert_array_equal(relu(x), nn.relu(x))
    np.testing.assert_array_equal(jax.grad(lambda v: relu(v).sum())(x), jax.grad(lambda v: nn.relu(v).sum())(x))
    assert bool(jnp.isnan(relu(jnp.array([jnp.nan])))[0])  # a NaN reaches the loss, where it is caught


def test_dueling_advantages_have_zero_mean_per_state():
    net = make_network(4, hidden_sizes=(16,), dueling=True)
    obs = jax.random.normal(jax.random.key(1), (32, 6))
    params = net.init(jax.random.key(0), obs)
    q, state = net.apply(params, obs, capture_intermediates=True)
    value = state["intermediates"]["head"]["value"]["__call__"][0]  # [B, 1]
    advantage = q - value
    np.testing.assert_allclose(advantage.mean(axis=-1), 0.0, atol=1e-6)
    raw = state["intermediates"]["head"]["advantage"]["__call__"][0]
    assert float(jnp.abs(raw.mean(axis=-1)).max()) > 1e-3  # the raw stream is not centred


def test_uint8_observations_are_cast():
    net = make_network(2, hidden_sizes=(8,))
    obs = jnp.full((2, 3, 3), 255, jnp.uint8)
    params = net.init(jax.random.key(0), obs)
    assert net.apply(params, obs).dtype == jnp.float32


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(hidden_sizes=(0,)), "hidden_sizes=0"),
        (dict(activation="sigmoidish"), "activation='sigmoidish'.*relu"),
    ],
)
def test_network_config_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NetworkConfig(**kwargs)


@pytest.mark.parametrize(
    ("torso", "obs_shape", "features"),
    [("minatar", (10, 10, 4), 128), ("nature", (84, 84, 4), 512)],
)
def test_cnn_torsos_have_the_papers_layers(torso, obs_shape, features):
    net = make_network(6, obs_shape=obs_shape, torso=torso)
    obs = jnp.zeros((2, *obs_shape), jnp.uint8)
    params = net.init(jax.random.key(0), obs)
    kernels = [x.shape for x in jax.tree.leaves(params) if x.ndim == 4]
    if torso == "minatar":
        assert kernels == [(3, 3, 4, 16)]
    else:
        assert kernels == [(8, 8, 4, 32), (4, 4, 32, 64), (3, 3, 64, 64)]
    embedded = net.apply(params, obs, method=lambda m, x: m.torso(x))
    assert embedded.shape == (2, features)
    assert net.apply(params, obs).shape == (2, 6)


def test_auto_torso_follows_the_observation_shape():
    assert pick_torso((4,)) == "mlp" and pick_torso(None) == "mlp"
    assert pick_torso((10, 10, 6)) == "minatar" and pick_torso((84, 84, 4)) == "nature"
    assert isinstance(make_network(3, obs_shape=(10, 10, 4)).torso, MinAtarCNN)
    with pytest.raises(ValueError, match=r"torso='nature' needs \[H, W, C\] observations; got shape \(4,\)"):
        make_network(3, obs_shape=(4,), torso="nature")
    with pytest.raises(ValueError, match="torso='resnet' is invalid"):
        NetworkConfig(torso="resnet")


def test_inputs_are_scaled_on_device_by_dtype():
    np.testing.assert_allclose(scale_inputs(jnp.array([0, 51, 255], jnp.uint8)), [0.0, 0.2, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(scale_inputs(jnp.array([True, False])), [1.0, 0.0])
    np.testing.assert_array_equal(scale_inputs(jnp.array([-3.0, 7.5])), [-3.0, 7.5])


@pytest.mark.parametrize(("shape", "features", "size"), [((3, 10, 10, 4), 16, 3), ((2, 9, 7, 5), 6, 2)])
def test_the_shifted_view_convolution_is_flax_conv_forward_and_backward(shape, features, size):
    """``ShiftedViewConv`` (the MinAtar CNN's lowering) draws ``nn.Conv``'s parameters under the
    same name, and computes its output and its gradients up to float rounding."""
    x = jax.random.normal(jax.random.key(1), shape)
    conv = nn.Conv(features, (size, size), padding="VALID", name="Conv_0")
    shifted = ShiftedViewConv(features, size, name="Conv_0")
    params = conv.init(jax.random.key(0), x)
    same = shifted.init(jax.random.key(0), x)
    jax.tree.map(np.testing.assert_array_equal, same, params)

    def loss(module):
        return lambda p: jnp.sum(jnp.sin(module.apply(p, x)))

    np.testing.assert_allclose(shifted.apply(params, x), conv.apply(params, x), rtol=1e-5, atol=1e-5)
    grads = jax.grad(loss(shifted))(params), jax.grad(loss(conv))(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), *grads)
