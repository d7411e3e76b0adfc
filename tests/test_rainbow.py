"""The two Rainbow parts beside DQN's: the categorical targets (C51), the categorical head, noisy
layers and their noise, the learner's independent draws, host acting, the config and the presets."""

import dataclasses

import envs_for_tests
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from envs_for_tests import counting_config
from flat import flat

from jaxdqn import targets
from jaxdqn.agent import make_agent, make_optimizer
from jaxdqn.agent.host_forward import HostQ
from jaxdqn.agent.learners import DrawnNoise, categorical_loss, make_learner
from jaxdqn.agent.networks import CategoricalHead, NoisyDense, categorical_support, make_network, noise_factors
from jaxdqn.builder import fields_of
from jaxdqn.cli import parse_train_config
from jaxdqn.config import (
    AgentConfig,
    ExplorationConfig,
    NetworkConfig,
    ReplayConfig,
    TrainConfig,
)
from jaxdqn.host.training import train
from jaxdqn.presets import get_preset
from jaxdqn.types import Batch

envs_for_tests.register()
Z = jnp.linspace(-2.0, 2.0, 5)  # atoms -2, -1, 0, 1, 2


# --- categorical targets -------------------------------------------------------------------------


def test_projection_splits_each_atom_between_its_two_neighbours():
    # one atom at 0.25 puts 3/4 of its mass on 0 and 1/4 on 1
    np.testing.assert_allclose(
        targets.categorical_l2_project(jnp.full(5, 0.25), jnp.eye(5)[2], Z), [0, 0, 0.75, 0.25, 0]
    )
    # a shift by 1.5 atoms: 2 -> 3.5 is clipped onto 2; -1 -> 0.5 is split half and half
    shifted = targets.categorical_l2_project(Z + 1.5, jnp.full(5, 0.2), Z)
    np.testing.assert_allclose(shifted, [0.0, 0.1, 0.2, 0.2, 0.5], atol=1e-6)


def test_projection_onto_its_own_support_is_the_identity_and_conserves_mass():
    rng = np.random.default_rng(0)
    probs = jax.nn.softmax(jnp.asarray(rng.normal(size=(64, 5)), jnp.float32))
    np.testing.assert_allclose(jax.vmap(targets.categorical_l2_project, (None, 0, None))(Z, probs, Z), probs, atol=1e-6)
    z_p = jnp.asarray(rng.uniform(-6, 6, size=(64, 5)), jnp.float32)  # many atoms beyond the edges
    projected = jax.vmap(targets.categorical_l2_project, (0, 0, None))(z_p, probs, Z)
    np.testing.assert_allclose(projected.sum(axis=-1), 1.0, atol=1e-6)
    assert float(projected.min()) >= 0.0


def test_projection_puts_atoms_beyond_the_support_on_its_edges():
    np.testing.assert_allclose(targets.categorical_l2_project(jnp.full(5, 9.0), jnp.full(5, 0.2), Z), jnp.eye(5)[4])
    np.testing.assert_allclose(targets.categorical_l2_project(jnp.full(5, -9.0), jnp.full(5, 0.2), Z), jnp.eye(5)[0])
    # atoms exactly at the edges stay there
    np.testing.assert_allclose(targets.categorical_l2_project(Z, jnp.eye(5)[4], Z), jnp.eye(5)[4])


def test_projection_onto_an_uneven_support():
    z_q = jnp.array([0.0, 1.0, 4.0])
    # 2.5 lies halfway between 1 and 4
    np.testing.assert_allclose(targets.categorical_l2_project(jnp.array([2.5]), jnp.ones(1), z_q), [0, 0.5, 0.5])


def test_projection_matches_the_dense_triangle_kernel():
    """The binary-search form against Bellemare et al.'s definition, written densely: target atom j
    gets sum_i p_i * max(0, 1 - |clip(z_i) - z_j| / gap)."""
    rng = np.random.default_rng(1)
    z_q = jnp.linspace(-10.0, 10.0, 51)
    gap = 20.0 / 50
    for _ in range(5):
        z_p = jnp.asarray(rng.uniform(-12, 12) + rng.uniform(0, 1) * z_q, jnp.float32)
        probs = jax.nn.softmax(jnp.asarray(rng.normal(size=51), jnp.float32))
        clipped = jnp.clip(z_p, -10.0, 10.0)
        dense = jnp.sum(jnp.clip(1 - jnp.abs(clipped[None, :] - z_q[:, None]) / gap, 0, 1) * probs, axis=1)
        np.testing.assert_allclose(targets.categorical_l2_project(z_p, probs, z_q), dense, atol=2e-6)


def test_a_terminal_transition_collapses_the_target_onto_the_reward():
    logits_t = jnp.asarray(np.random.default_rng(2).normal(size=(2, 5)), jnp.float32)
    logits_tm1 = jnp.zeros((2, 5))
    loss = targets.categorical_q_learning(Z, logits_tm1, 1, jnp.array(0.5), jnp.array(0.0), Z, logits_t)
    # the target is half on 0 and half on 1, whatever logits_t says; the prediction is uniform
    assert float(loss) == pytest.approx(-np.log(0.2), rel=1e-6)
    sharp = jnp.zeros((2, 5)).at[1].set(jnp.array([-50.0, -50.0, 0.0, 0.0, -50.0]))
    loss = targets.categorical_q_learning(Z, sharp, 1, jnp.array(0.5), jnp.array(0.0), Z, logits_t)
    assert float(loss) == pytest.approx(np.log(2.0), rel=1e-5)  # cross-entropy of (1/2, 1/2) with itself


def test_categorical_q_learning_bootstraps_from_the_greedy_action_and_double_from_the_selector():
    # action 0's distribution sits on 2 (Q = 2), action 1's on -2 (Q = -2)
    logits_t = jnp.array([[-50.0, -50, -50, -50, 0], [0.0, -50, -50, -50, -50]])
    logits_tm1 = jnp.zeros((2, 5))
    r, d = jnp.array(0.0), jnp.array(0.5)
    # greedy: action 0, atoms shrink to 0.5 * 2 = 1 -> all mass on atom 1
    expected = -jax.nn.log_softmax(logits_tm1[0])[3]
    plain = targets.categorical_q_learning(Z, logits_tm1, 0, r, d, Z, logits_t)
    assert float(plain) == pytest.approx(float(expected), rel=1e-6)
    # a selector that prefers action 1 bootstraps from -2 * 0.5 = -1 -> atom -1
    double = targets.categorical_double_q_learning(Z, logits_tm1, 0, r, d, Z, logits_t, jnp.array([0.0, 1.0]))
    assert float(double) == pytest.approx(float(-jax.nn.log_softmax(logits_tm1[0])[1]), rel=1e-6)
    # the gradient reaches only the taken action's logits, and none flows into the target
    grads = jax.grad(lambda lt, lt1: targets.categorical_q_learning(Z, lt1, 0, r, d, Z, lt), argnums=(0, 1))(
        logits_t, logits_tm1
    )
    assert not np.asarray(grads[0]).any() and not np.asarray(grads[1][1]).any() and np.asarray(grads[1][0]).any()


# --- the categorical head ------------------------------------------------------------------------


def test_categorical_head_reads_q_as_the_expectation_and_duels_over_atoms():
    head = CategoricalHead(num_actions=3, num_atoms=7, v_min=-3.0, v_max=3.0, dueling=True)
    features = jnp.asarray(np.random.default_rng(3).normal(size=(4, 6)), jnp.float32)
    params = head.init(jax.random.key(0), features)
    logits = head.apply(params, features, method="logits")
    assert logits.shape == (4, 3, 7)
    value = nn.Dense(7).apply({"params": params["params"]["value"]}, features)
    # dueling over atoms: the advantages have zero mean over actions for every atom
    np.testing.assert_allclose(logits.mean(axis=1), value, atol=1e-5)
    q = head.apply(params, features)
    expected = (jax.nn.softmax(logits) * jnp.linspace(-3.0, 3.0, 7)).sum(-1)
    np.testing.assert_allclose(q, expected, rtol=1e-5, atol=1e-6)


def test_distributional_network_from_the_config():
    cfg = NetworkConfig(hidden_sizes=(8,), distributional=True, num_atoms=11, v_min=-5.0, v_max=5.0)
    network = make_network(4, obs_shape=(3,), **fields_of(cfg))
    assert isinstance(network.head, CategoricalHead)
    np.testing.assert_array_equal(network.head.support, categorical_support(-5.0, 5.0, 11))
    params = network.init(jax.random.key(0), jnp.zeros((1, 3)))
    assert network.apply(params, jnp.zeros((2, 3))).shape == (2, 4)
    assert network.apply(params, jnp.zeros((2, 3)), method="logits").shape == (2, 4, 11)


# --- noisy layers --------------------------------------------------------------------------------


def noisy_layer(features=6, fan_in=400, sigma0=0.5):
    layer = NoisyDense(features, sigma0)
    return layer, layer.init(jax.random.key(0), jnp.zeros((1, fan_in)))


def test_noisy_dense_init_follows_fortunato():
    fan_in = 400
    _, variables = noisy_layer(fan_in=fan_in)
    params, bound = variables["params"], 1 / np.sqrt(fan_in)
    for name in ("mu_kernel", "mu_bias"):
        values = np.asarray(params[name])
        assert values.min() >= -bound and values.max() <= bound
    assert np.asarray(params["mu_kernel"]).std() == pytest.approx(bound / np.sqrt(3), rel=0.05)  # U[-b, b]
    for name in ("sigma_kernel", "sigma_bias"):
        np.testing.assert_allclose(params[name], 0.5 / np.sqrt(fan_in), rtol=1e-6)
    assert set(variables["noise"]) == {"f_in", "f_out"}


def test_noisy_dense_applies_factorised_noise_and_its_mean_without_noise():
    layer, variables = noisy_layer(features=3, fan_in=5)
    p = variables["params"]
    x = jnp.asarray(np.random.default_rng(4).normal(size=(2, 5)), jnp.float32)
    eps_in, eps_out = jnp.asarray([0.3, -1.2, 2.0, 0.0, -0.5]), jnp.asarray([1.5, -0.1, 0.7])
    f = lambda e: jnp.sign(e) * jnp.sqrt(jnp.abs(e))
    weight = p["mu_kernel"] + p["sigma_kernel"] * jnp.outer(f(eps_in), f(eps_out))
    bias = p["mu_bias"] + p["sigma_bias"] * f(eps_out)
    noisy = layer.apply({"params": p, "noise": {"f_in": f(eps_in), "f_out": f(eps_out)}}, x)
    np.testing.assert_allclose(noisy, x @ weight + bias, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(layer.apply({"params": p}, x), x @ p["mu_kernel"] + p["mu_bias"], rtol=1e-6)


def test_noisy_weights_have_the_mean_and_variance_of_factorised_noise():
    """Over many draws the effective weight ``mu + sigma f(e_i) f(e_j)`` has mean ``mu`` and
    variance ``sigma**2 (E|e|)**2 = sigma**2 * 2 / pi`` (``E f(e)^2 = E|e|``)."""
    layer, variables = noisy_layer(features=4, fan_in=3, sigma0=0.5)
    p = variables["params"]
    eye = jnp.eye(3)  # row i of the output is row i of the weight matrix (plus the bias)
    keys = jax.random.split(jax.random.key(1), 20_000)

    def weight(key):
        k_in, k_out = jax.random.split(key)
        noise = {"f_in": noise_factors(k_in, (3,)), "f_out": noise_factors(k_out, (4,))}
        return layer.apply({"params": p, "noise": noise}, eye) - layer.apply({"params": p, "noise": noise}, 0 * eye)

    weights = jax.vmap(weight)(keys)
    np.testing.assert_allclose(weights.mean(0), p["mu_kernel"], atol=0.01)
    np.testing.assert_allclose(weights.var(0), (0.5 / np.sqrt(3)) ** 2 * 2 / np.pi, rtol=0.05)


def rainbow_agent(hidden=(16,), num_actions=3, obs_dim=4, **network):
    cfg = NetworkConfig(hidden_sizes=hidden, dueling=True, distributional=True, num_atoms=11, noisy=True, **network)
    net = make_network(num_actions, obs_shape=(obs_dim,), **fields_of(cfg))
    return net, make_agent(net, make_optimizer(), double=True)


def test_the_update_draws_fresh_independent_noise_for_each_pass():
    net, agent = rainbow_agent()
    passes, rows = [], []  # each pass's kind and noise (as traced), each pass's noise rows (as run)

    def record(kind, key):
        passes.append((kind, type(key)))
        jax.debug.callback(lambda drawn: rows.append(np.asarray(drawn).tobytes()), key.rows)

    class Recording:
        support = agent.q_values.support

        def __call__(self, params, obs, key=None):
            record("q", key)
            return agent.q_values(params, obs, key)

        def logits(self, params, obs, key=None):
            record("logits", key)
            return agent.q_values.logits(params, obs, key)

        def noise_size(self, obs_shape, dtype):
            return agent.q_values.noise_size(obs_shape, dtype)

    learner = make_learner("q_learning", Recording(), double=True)
    recording = make_agent(net, make_optimizer(), learner)
    state = recording.init(jax.random.key(0), np.zeros(4, np.float32))
    batch = Batch(
        obs_tm1=jnp.ones((8, 4)),
        a_tm1=jnp.zeros(8, jnp.int32),
        r_t=jnp.ones(8),
        discount_t=jnp.full(8, 0.9),
        obs_t=jnp.ones((8, 4)),
        index=jnp.zeros(8, jnp.int32),
        weight=jnp.ones(8),
    )
    update = jax.jit(recording.update)  # traced once, run twice
    first, _, _ = update(state, batch, jnp.ones(8))
    jax.block_until_ready(update(first, batch, jnp.ones(8)))
    jax.effects_barrier()
    assert passes == [("logits", DrawnNoise), ("logits", DrawnNoise), ("q", DrawnNoise)]  # online, target, selector
    assert len(rows) == 6 and len(set(rows)) == 6  # three independent draws per update, fresh at every update


def test_noise_drawn_ahead_is_the_noise_the_updates_key_draws():
    """A learner that draws randomness of its own gets the update's key instead, and draws the
    network's noise from it inside the update: the same draws, so the same training."""
    net, agent = rainbow_agent()
    by_key = make_agent(net, make_optimizer(), agent.learner._replace(draws_noise=True))
    example = np.zeros(4, np.float32)
    ahead, inside = agent.init(jax.random.key(0), example), by_key.init(jax.random.key(0), example)
    assert ahead.noise.shape == (3, agent.q_values.noise_size((4,), np.float32)) and inside.noise is None
    batch = Batch(
        obs_tm1=jax.random.normal(jax.random.key(1), (8, 4)),
        a_tm1=jnp.zeros(8, jnp.int32),
        r_t=jnp.ones(8),
        discount_t=jnp.full(8, 0.9),
        obs_t=jax.random.normal(jax.random.key(2), (8, 4)),
        index=jnp.zeros(8, jnp.int32),
        weight=jnp.ones(8),
    )
    for _ in range(3):
        ahead, _, ahead_metrics = agent.update(ahead, batch, jnp.ones(8))
        inside, _, inside_metrics = by_key.update(inside, batch, jnp.ones(8))
        assert float(ahead_metrics["loss"]) == pytest.approx(float(inside_metrics["loss"]), rel=1e-5)
    np.testing.assert_allclose(flat(ahead.params), flat(inside.params), rtol=1e-5, atol=1e-6)


def test_noisy_network_noise_changes_q_and_none_means_the_mean_weights():
    _, agent = rainbow_agent()
    state = agent.init(jax.random.key(0), np.zeros(4, np.float32))
    obs = jnp.ones((2, 4))
    q = agent.q_values
    assert q.noise_size((4,), jnp.float32) == (4 + 16) + (16 + 11) + (16 + 33)  # (in + out) per noisy layer
    mean = q(state.params, obs)
    np.testing.assert_array_equal(mean, q.apply(state.params, obs, None))
    a, b = q(state.params, obs, jax.random.key(1)), q(state.params, obs, jax.random.key(2))
    assert not np.allclose(a, mean) and not np.allclose(a, b)
    np.testing.assert_array_equal(a, q(state.params, obs, jax.random.key(1)))


@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("dueling", [False, True])
@pytest.mark.parametrize("obs_shape", [(6,), (10, 10, 4)], ids=["mlp", "minatar-cnn"])
def test_host_acting_gives_the_device_actions_for_distributional_and_noisy_networks(noisy, dueling, obs_shape):
    cfg = NetworkConfig(hidden_sizes=(32, 16), dueling=dueling, distributional=True, num_atoms=21, noisy=noisy)
    net = make_network(4, obs_shape=obs_shape, **fields_of(cfg))
    agent = make_agent(net, make_optimizer())
    grid = len(obs_shape) == 3  # MinAtar's bool grids
    example = np.zeros(obs_shape, bool if grid else np.float32)
    states = jax.vmap(agent.init, in_axes=(0, None))(jax.random.split(jax.random.key(0), 3), example)
    rng = np.random.default_rng(5)
    obs = rng.random((3, 50, *obs_shape)) < 0.2 if grid else rng.normal(size=(3, 50, *obs_shape)).astype(np.float32)
    size = agent.q_values.noise_size(obs_shape, example.dtype)
    noise = np.asarray(noise_factors(jax.random.key(6), (3, 50, size))) if noisy else None
    device = np.asarray(jax.vmap(agent.q_values.apply)(states.params, obs, noise))
    host_q = HostQ(net, obs[0, 0], noise_tree=agent.q_values.noise_tree)
    host_q.bind(jax.tree.map(np.asarray, states.params))
    host = host_q(obs, noise)
    np.testing.assert_allclose(host, device, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(host.argmax(-1), device.argmax(-1))


def test_the_categorical_learner_returns_the_cross_entropy_as_priority():
    _, agent = rainbow_agent()
    assert agent.learner.loss.func is categorical_loss
    state = agent.init(jax.random.key(0), np.zeros(4, np.float32))
    batch = Batch(
        obs_tm1=jnp.ones((8, 4)),
        a_tm1=jnp.arange(8, dtype=jnp.int32) % 3,
        r_t=jnp.ones(8),
        discount_t=jnp.zeros(8),
        obs_t=jnp.ones((8, 4)),
        index=jnp.zeros(8, jnp.int32),
        weight=jnp.ones(8),
    )
    per_sample, priority, metrics = agent.learner.loss(state.params, state.target_params, batch, None, None)
    np.testing.assert_array_equal(per_sample, priority)
    assert set(metrics) == {"q_mean", "q_max", "q_state_std", "cross_entropy_mean"} and float(per_sample.min()) > 0


# --- config, presets, flags ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "fields, match",
    [
        (dict(num_atoms=1), r"num_atoms=1 is invalid: must be an integer >= 2"),
        (dict(v_min=5.0, v_max=5.0), r"v_max=5.0 is invalid: must be greater than v_min=5.0"),
        (dict(v_min=float("nan")), r"v_min=nan is invalid"),
        (dict(noisy_sigma0=-0.1), r"noisy_sigma0=-0.1 is invalid"),
    ],
)
def test_bad_distributional_and_noisy_settings_are_refused_by_name(fields, match):
    with pytest.raises(ValueError, match=match):
        NetworkConfig(**fields)


def resolved(cfg: TrainConfig):
    """The exploration values a run of ``cfg`` acts with (``build_core`` passes these to its actor)."""
    return cfg.explore.resolved(cfg.network.noisy)


def test_noisy_nets_default_epsilon_to_zero_unless_set():
    assert (resolved(TrainConfig()).start_e, resolved(TrainConfig()).end_e) == (1.0, 0.05)
    noisy = TrainConfig(network=NetworkConfig(noisy=True))
    assert (resolved(noisy).start_e, resolved(noisy).end_e) == (0.0, 0.0)
    chosen = TrainConfig(network=NetworkConfig(noisy=True), explore=ExplorationConfig(start_e=0.5))
    assert (resolved(chosen).start_e, resolved(chosen).end_e) == (0.5, 0.0)
    with pytest.raises(ValueError, match=r"start_e=0.0 is invalid: an exponential schedule needs start_e and end_e"):
        TrainConfig(network=NetworkConfig(noisy=True), explore=ExplorationConfig(schedule="exponential"))


def test_flags_turn_a_dqn_preset_into_c51_with_noisy_nets():
    flags = ["--preset", "cartpole", "--network.distributional", "--network.num-atoms", "21"]
    flags += ["--network.v-min", "-50", "--network.v-max", "50", "--network.noisy", "--network.noisy-sigma0", "0.4"]
    cfg = parse_train_config(flags)
    assert (cfg.network.num_atoms, cfg.network.v_min, cfg.network.v_max, cfg.network.noisy_sigma0) == (21, -50, 50, 0.4)
    assert resolved(cfg).start_e == 0.0  # the cartpole preset leaves epsilon to the network


def test_rainbow_presets_hold_the_published_settings():
    c51 = get_preset("c51")
    assert (c51.network.num_atoms, c51.network.v_min, c51.network.v_max) == (101, -100.0, 100.0)
    assert c51.optim.adam_eps == pytest.approx(0.01 / 128) and c51.optim.learning_rate == 2.5e-4
    assert dataclasses.replace(c51, network=get_preset("cartpole").network, optim=get_preset("cartpole").optim) == (
        get_preset("cartpole")
    )
    for name in ("rainbow", "rainbow-minatar", "rainbow-atari"):
        cfg = get_preset(name)
        assert cfg.network.distributional and cfg.network.noisy and cfg.network.dueling and cfg.agent.double
        assert (cfg.network.num_atoms, cfg.network.noisy_sigma0, cfg.replay.n_step) == (51, 0.5, 3)
        assert (cfg.replay.prioritized, cfg.replay.alpha, cfg.replay.beta0) == (True, 0.5, 0.4)
        assert resolved(cfg).start_e == resolved(cfg).end_e == 0.0
    minatar = get_preset("rainbow-minatar")
    assert (minatar.optim.learning_rate, minatar.optim.adam_eps, minatar.replay.batch_size) == (1e-4, 3.125e-4, 32)
    assert minatar.agent.target_update_period * minatar.loop.train_freq == 1000 and minatar.loop.learning_starts == 1000
    assert (minatar.network.v_min, minatar.network.v_max) == (-10.0, 10.0)  # MinAtar's 0/1 rewards, as C51 on Atari
    atari = get_preset("rainbow-atari")
    assert (atari.optim.learning_rate, atari.optim.adam_eps, atari.network.v_max) == (6.25e-5, 1.5e-4, 10.0)
    assert atari.agent.target_update_period * atari.loop.train_freq == 8_000 and atari.loop.learning_starts == 20_000


@pytest.mark.slow
def test_a_rainbow_run_acts_the_same_on_the_host_and_on_device():
    cfg = counting_config(
        network=NetworkConfig(hidden_sizes=(16,), dueling=True, distributional=True, num_atoms=11, noisy=True),
        agent=AgentConfig(double=True),
        explore=ExplorationConfig(),  # epsilon 0: every action is the noisy network's
        replay=ReplayConfig(capacity=1000, batch_size=16, n_step=3, prioritized=True),
    )
    on_host = train(cfg, progress=False)
    on_device = train(dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, host_acting=False)), progress=False)
    assert (on_host.summary["acting"], on_device.summary["acting"]) == ("host", "device")
    np.testing.assert_array_equal(on_host.state.replay.action, on_device.state.replay.action)
    jax.tree.map(np.testing.assert_array_equal, on_host.state.agent.params, on_device.state.agent.params)
    actions = np.asarray(on_host.state.replay.action)
    assert len(np.unique(actions)) > 1  # the noise makes the greedy choice vary


def test_jaxdqn_eval_of_a_rainbow_run_uses_the_mean_weights(tmp_path):
    from jaxdqn.host.evaluation import evaluate_run

    network = NetworkConfig(hidden_sizes=(16,), distributional=True, num_atoms=11, noisy=True)
    result = train(counting_config(network=network, explore=ExplorationConfig(), out=str(tmp_path)), progress=False)
    first, again = (evaluate_run(tmp_path, episodes=3, seed=4) for _ in range(2))
    assert first["returns"] == again["returns"]  # no noise: the same greedy policy each time
    # the counting env is deterministic, so the run's own final (mean-weight) evaluation agrees
    assert [r["mean"] for r in first["per_seed"]] == result.summary["final_eval_return"]
