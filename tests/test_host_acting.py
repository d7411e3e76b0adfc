import dataclasses

import envs_for_tests
import flax.linen as nn
import jax
import numpy as np
import pytest
from envs_for_tests import counting_config
from flat import flat

from jaxdqn.agent import host_forward as host_acting
from jaxdqn.agent.host_forward import HostQ, supports
from jaxdqn.agent.networks import MLP, QHead, QNetwork, make_network
from jaxdqn.config import ExplorationConfig
from jaxdqn.host.training import train

envs_for_tests.register()


def host_q_of(network, example_obs):
    return HostQ(network, example_obs)


def members(network, obs, num_members):
    """The parameters of ``num_members`` inits stacked (numpy leaves ``[S, *shape]``, as
    ``HostQ.bind`` takes them) and the flax trees of each."""
    trees = [network.init(jax.random.key(s), obs[0]) for s in range(num_members)]
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]), *trees), trees


@pytest.mark.parametrize("dueling", [False, True], ids=["q-head", "dueling"])
@pytest.mark.parametrize("activation", ["relu", "tanh", "gelu", "silu", "elu"])
def test_host_q_equals_the_flax_network(activation, dueling):
    network = make_network(3, hidden_sizes=(32, 16), activation=activation, dueling=dueling)
    obs = np.random.default_rng(0).normal(size=(4, 5, 6)).astype(np.float32)  # [S, N, D]
    flat, trees = members(network, obs, 4)
    host_q = host_q_of(network, obs[0, 0])
    host_q.bind(flat)
    q = host_q(obs)
    expected = np.stack([np.asarray(network.apply(tree, obs[s])) for s, tree in enumerate(trees)])
    assert q.shape == (4, 5, 3) and q.dtype == np.float32
    np.testing.assert_allclose(q, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.uint8, np.bool_])
def test_host_q_scales_compact_inputs_as_the_network_does(dtype):
    network = make_network(2, hidden_sizes=(8,))
    obs = np.random.default_rng(1).integers(0, 256 if dtype == np.uint8 else 2, size=(2, 3, 5)).astype(dtype)
    flat, trees = members(network, obs, 2)
    host_q = host_q_of(network, obs[0, 0])
    host_q.bind(flat)
    expected = np.stack([np.asarray(network.apply(tree, obs[s])) for s, tree in enumerate(trees)])
    np.testing.assert_allclose(host_q(obs), expected, rtol=1e-5, atol=1e-6)


def test_the_nature_cnn_acts_on_device_and_host_q_says_why():
    network = make_network(4, obs_shape=(84, 84, 4))
    assert not supports(network) and supports(make_network(4))
    with pytest.raises(ValueError, match="host acting needs a numpy forward for each of its modules"):
        host_q_of(network, np.zeros((84, 84, 4), np.uint8))


@pytest.mark.parametrize(
    "head", [{}, {"dueling": True}, {"distributional": True}], ids=["q-head", "dueling", "distributional"]
)
def test_the_minatar_cnn_on_the_host_equals_the_flax_network(head):
    network = make_network(6, obs_shape=(10, 10, 4), **head)
    assert supports(network)
    obs = np.random.default_rng(2).random((3, 5, 10, 10, 4)) < 0.2  # [S, N, H, W, C] bool grids
    flat, trees = members(network, obs, 3)
    host_q = host_q_of(network, obs[0, 0])
    host_q.bind(flat)
    expected = np.stack([np.asarray(network.apply(tree, obs[s])) for s, tree in enumerate(trees)])
    assert host_q(obs).shape == (3, 5, 6)
    np.testing.assert_allclose(host_q(obs), expected, rtol=1e-5, atol=1e-5)


def test_the_shifted_view_convolution_is_flax_conv():
    conv = nn.Conv(7, (3, 3), padding="VALID")
    x = np.random.default_rng(3).normal(size=(2, 4, 9, 6, 5)).astype(np.float32)  # [S, N, H, W, C]
    trees = [conv.init(jax.random.key(s), x[s]) for s in range(2)]
    layer = {
        "kernel": np.stack([np.asarray(t["params"]["kernel"]) for t in trees]),
        "bias": np.stack([np.asarray(t["params"]["bias"])[None] for t in trees]),
    }
    expected = np.stack([np.asarray(conv.apply(t, x[s])) for s, t in enumerate(trees)])
    got = host_acting.conv_valid(layer)(x)
    assert got.shape == (2, 4, 7, 4, 7)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


class HalvedQHead(QHead):
    """A head of its own (a subclass, so it must not inherit QHead's numpy forward)."""

    @nn.compact
    def __call__(self, features):
        return 0.5 * nn.Dense(self.num_actions)(features)


def test_a_head_that_declares_a_numpy_forward_acts_on_the_host(monkeypatch):
    network = QNetwork(torso=MLP((8,)), head=HalvedQHead(3))
    assert not supports(network)  # QHead's forward is not HalvedQHead's
    halved = lambda params: lambda x: 0.5 * host_acting.dense(params["Dense_0"])(x)
    monkeypatch.setitem(host_acting.NUMPY_FORWARDS, HalvedQHead, lambda module: halved)
    assert supports(network)
    obs = np.random.default_rng(4).normal(size=(2, 5, 6)).astype(np.float32)
    flat, trees = members(network, obs, 2)
    host_q = host_q_of(network, obs[0, 0])
    host_q.bind(flat)
    expected = np.stack([np.asarray(network.apply(tree, obs[s])) for s, tree in enumerate(trees)])
    np.testing.assert_allclose(host_q(obs), expected, rtol=1e-5, atol=1e-6)


def test_bind_rejects_parameters_of_another_network():
    network = make_network(2, hidden_sizes=(8,))
    host_q = host_q_of(network, np.zeros(3, np.float32))
    other = make_network(2, hidden_sizes=(9,))
    params, _ = members(other, np.zeros((1, 1, 3), np.float32), 2)
    with pytest.raises(ValueError, match=r"params of shapes .*\(2, 3, 9\).* do not match the network's .*\(3, 8\)"):
        host_q.bind(params)


@pytest.mark.parametrize(
    "explore",
    [
        ExplorationConfig(start_e=1.0, end_e=0.0, exploration_fraction=0.3),
        # the actors' own forms agree in tests/test_exploration.py; these add the whole loop
        pytest.param(
            ExplorationConfig(policy="boltzmann", start_temperature=2.0, end_temperature=0.1), marks=pytest.mark.slow
        ),
        pytest.param(
            ExplorationConfig(policy="value-noise", start_eta=2.0, end_eta=0.1, count_beta=0.5), marks=pytest.mark.slow
        ),
    ],
    ids=["epsilon-greedy", "boltzmann", "value-noise-with-counts"],
)
def test_training_acts_the_same_on_the_host_and_on_device(explore):
    cfg = counting_config(explore=explore)
    on_host = train(cfg, progress=False)
    on_device = train(dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, host_acting=False)), progress=False)
    np.testing.assert_array_equal(on_host.state.replay.action, on_device.state.replay.action)
    np.testing.assert_array_equal(flat(on_host.state.agent.params), flat(on_device.state.agent.params))
    assert on_host.summary["final_eval_return"] == on_device.summary["final_eval_return"]
    assert (on_host.summary["acting"], on_device.summary["acting"]) == ("host", "device")


def test_host_acting_shards_enough_members_over_the_two_cpu_devices():
    import jax

    from jaxdqn import core

    split = (jax.devices()[0], jax.devices()[1])
    assert core.placements(8, acts_on_host=False) == split  # device acting: actor and learner apart
    assert core.placements(6, acts_on_host=True) == split  # too small an update to split
    assert core.placements(9, acts_on_host=True) == split  # cannot be halved
    actor, learner = core.placements(8, acts_on_host=True)
    assert actor == learner and set(learner.device_set) == set(jax.devices()[:2])


@pytest.mark.slow
def test_sharded_members_train_as_on_one_learner_device(monkeypatch):
    from jaxdqn import core

    cfg = counting_config(num_seeds=8, explore=ExplorationConfig(start_e=1.0, end_e=0.0, exploration_fraction=0.3))
    sharded = train(cfg, progress=False)
    assert all(len(leaf.sharding.device_set) == 2 for leaf in jax.tree.leaves(sharded.state.agent.params))
    monkeypatch.setattr(core, "SHARD_MIN_MEMBERS", 10**6)
    single = train(cfg, progress=False)
    assert all(len(leaf.sharding.device_set) == 1 for leaf in jax.tree.leaves(single.state.agent.params))
    np.testing.assert_array_equal(sharded.state.replay.action, single.state.replay.action)
    np.testing.assert_allclose(flat(sharded.state.agent.params), flat(single.state.agent.params), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("end_e", [1.0, 0.0])
def test_acting_computes_q_values_only_where_some_env_acts_greedily(monkeypatch, end_e):
    calls = []
    bind = host_acting.HostQ.bind

    def counting_bind(self, params):  # the loop calls the bound forwards
        bind(self, params)
        self.blocks = [(m, lambda *args, f=f: calls.append(1) or f(*args)) for m, f in self.blocks]

    monkeypatch.setattr(host_acting.HostQ, "bind", counting_bind)
    cfg = counting_config(explore=ExplorationConfig(start_e=1.0, end_e=end_e, exploration_fraction=0.3))
    train(cfg, progress=False)
    vector_steps = cfg.total_steps // cfg.num_envs
    assert len(calls) == 0 if end_e == 1.0 else 0 < len(calls) < vector_steps


def test_host_q_before_bind_says_so():
    network = make_network(2, hidden_sizes=(8,))
    with pytest.raises(RuntimeError, match=r"call bind\(params\) first"):
        host_q_of(network, np.zeros(3, np.float32))(np.zeros((1, 1, 3), np.float32))


def test_member_blocks_are_views_of_each_devices_members_and_host_q_acts_on_them():
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from jaxdqn.agent.host_forward import member_blocks
    from jaxdqn.agent.packing import pack

    network = make_network(3, hidden_sizes=(8,))
    obs = np.random.default_rng(5).normal(size=(4, 2, 5)).astype(np.float32)
    stacked, _ = members(network, obs, 4)
    host_q = host_q_of(network, obs[0, 0])
    host_q.bind(stacked)  # numpy: one block, as it is
    expected = host_q(obs)
    [(whole, tree)] = member_blocks(stacked)
    assert whole == slice(0, 4) and tree is stacked
    one_device = jax.device_put(stacked, jax.devices()[1])
    [(whole, tree)] = member_blocks(one_device)
    assert whole == slice(0, 4) and not jax.tree.leaves(tree)[0].flags.writeable  # a view, not a copy
    mesh = Mesh(np.array(jax.devices()[:2]), ("m",))
    packed = jax.device_put(jax.vmap(pack)(jax.tree.map(np.asarray, stacked)), NamedSharding(mesh, PartitionSpec("m")))
    blocks = member_blocks(packed)
    assert [members for members, _ in blocks] == [slice(0, 2), slice(2, 4)]
    for (members_, tree), leaf in zip(blocks, [packed.vectors[0]] * 2, strict=True):
        shard = next(s for s in leaf.addressable_shards if s.index[0].indices(4)[:2] == (members_.start, members_.stop))
        assert np.shares_memory(tree.vectors[0], np.asarray(shard.data))
    host_q.bind(packed)  # each device's members by their own forward
    np.testing.assert_array_equal(host_q(obs), expected)
    replicated = jax.device_put(stacked, NamedSharding(mesh, PartitionSpec()))
    assert [members for members, _ in member_blocks(replicated)] == [slice(0, 4)]  # one block, read once


def test_host_q_binds_views_that_act_as_contiguous_copies():
    network = make_network(3, hidden_sizes=(8,))
    host_q = host_q_of(network, np.zeros(4, np.float32))
    params, _ = members(network, np.zeros((1, 1, 4), np.float32), 3)
    rng = np.random.default_rng(0)
    # strided views: each member's leaf is not contiguous with the next
    params = jax.tree.map(
        lambda leaf: rng.standard_normal((*leaf.shape[:-1], leaf.shape[-1] + 7)).astype(np.float32)[..., 7:], params
    )
    obs = np.random.default_rng(1).standard_normal((3, 5, 4)).astype(np.float32)
    host_q.bind(params)
    strided = host_q(obs)
    host_q.bind(jax.tree.map(np.ascontiguousarray, params))
    np.testing.assert_allclose(strided, host_q(obs), rtol=1e-6)
