import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from chain import GAMMA, NUM_STATES, one_hot, q_star, random_walk_rows
from flat import flat
from jax.flatten_util import ravel_pytree

from jaxdqn import state_paths
from jaxdqn.agent import make_agent, make_optimizer
from jaxdqn.agent.agent import unravel
from jaxdqn.agent.learners import Learner, make_learner
from jaxdqn.agent.networks import make_network
from jaxdqn.builder import fields_of
from jaxdqn.config import AgentConfig, NetworkConfig, OptimizerConfig
from jaxdqn.replay import make_replay
from jaxdqn.types import Batch


def build(
    agent_cfg=AgentConfig(),
    net_cfg=NetworkConfig(hidden_sizes=(32, 32)),
    opt_cfg=OptimizerConfig(learning_rate=1e-3),
    num_actions=2,
):
    network = make_network(num_actions, **fields_of(net_cfg))
    return make_agent(network, make_optimizer(**fields_of(opt_cfg)), **fields_of(agent_cfg))


def random_batch(key, batch_size=16, obs_dim=4, num_actions=2):
    k1, k2, k3 = jax.random.split(key, 3)
    return Batch(
        obs_tm1=jax.random.normal(k1, (batch_size, obs_dim)),
        a_tm1=jax.random.randint(k2, (batch_size,), 0, num_actions),
        r_t=jax.random.normal(k3, (batch_size,)),
        discount_t=jnp.full((batch_size,), 0.99),
        obs_t=jax.random.normal(k1, (batch_size, obs_dim)) + 1.0,
        index=jnp.zeros((batch_size,), jnp.int32),
        weight=jnp.ones((batch_size,), jnp.float32),
    )


def test_init_state():
    agent = build()
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    jax.tree.map(np.testing.assert_array_equal, state.params, state.target_params)
    assert state.step.dtype == jnp.int32 and int(state.step) == 0
    expected = agent.network.init(jax.random.key(1), jnp.zeros((1, 4)))
    assert jax.tree.structure(state.params.unpack()) == jax.tree.structure({"params": expected["params"]})


def test_update_returns_td_and_metrics_and_syncs_target_on_period():
    agent = build(AgentConfig(target_update_period=3))
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    initial = state.params
    update = jax.jit(agent.update)
    for i in range(1, 7):
        state, td, metrics = update(state, random_batch(jax.random.key(i)), jnp.ones(16))
        assert td.shape == (16,)
        assert set(metrics) == {"loss", "q_mean", "q_max", "q_state_std", "td_abs_mean", "grad_norm"}
        assert all(np.isfinite(float(v)) for v in metrics.values())
        if i in (1, 2):
            np.testing.assert_array_equal(flat(state.target_params, False), flat(initial, False))
        if i in (3, 6):
            np.testing.assert_array_equal(flat(state.target_params, False), flat(state.params, False))
        if i in (4, 5):
            assert not np.array_equal(flat(state.target_params, False), flat(state.params, False))
    assert int(state.step) == 6


def test_target_sync_under_the_member_axis_keeps_each_members_period():
    """With ``member_axis``, the sync runs under a ``lax.cond`` on "due for any member": each
    member still syncs on its own period (a sweep's 2 and 3), and with one period for all the
    compiled update holds a real conditional, not a select over every parameter."""
    agent = build()
    members = jax.tree.map(lambda x: jnp.stack([x, x]), agent.init(jax.random.key(0), jnp.zeros(4)))
    members = state_paths.write(members, {("hyper", "target_update_period"): jnp.array([2.0, 3.0])})
    update = functools.partial(agent.update, log_metrics=False, member_axis="m")
    vmapped = jax.jit(jax.vmap(update, axis_name="m"))
    for i in range(1, 7):
        batch = jax.tree.map(lambda x: jnp.stack([x, x]), random_batch(jax.random.key(i)))
        previous = members.target_params
        members, _, _ = vmapped(members, batch, jnp.ones((2, 16)))
        for m, period in enumerate((2, 3)):
            expected = flat(members.params)[m] if i % period == 0 else flat(previous)[m]
            np.testing.assert_array_equal(flat(members.target_params)[m], expected)
    plain = build(AgentConfig(target_update_period=3))
    state = jax.tree.map(lambda x: jnp.stack([x, x]), plain.init(jax.random.key(0), jnp.zeros(4)))
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), random_batch(jax.random.key(1)))
    program = jax.jit(jax.vmap(functools.partial(plain.update, log_metrics=False, member_axis="m"), axis_name="m"))
    assert "conditional" in program.lower(state, batch, jnp.ones((2, 16))).compile().as_text()


def test_update_without_log_metrics_skips_only_the_gradient_norm():
    agent = build()
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    batch = random_batch(jax.random.key(1))
    logged, td, metrics = agent.update(state, batch, jnp.ones(16))
    assert float(metrics["grad_norm"]) > 0
    vmapped = jax.jit(jax.vmap(agent.update, in_axes=(0, 0, 0, None)))  # one unbatched flag for all members
    members = jax.tree.map(lambda x: jnp.stack([x, x]), (state, batch, jnp.ones(16)))
    for log_metrics in (False, True):
        unlogged, td_off, metrics_off = vmapped(*members, log_metrics)
        np.testing.assert_allclose(flat(unlogged.params)[1], flat(logged.params, False), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(td_off[0], td, rtol=1e-6)
        np.testing.assert_allclose(metrics_off["loss"][0], metrics["loss"], rtol=1e-6)
        expected = metrics["grad_norm"] if log_metrics else 0.0
        np.testing.assert_allclose(metrics_off["grad_norm"], [expected, expected], rtol=1e-6)


def test_polyak_target_update():
    agent = build(AgentConfig(target_update_period=1, tau=0.25))
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    old_target = state.target_params
    state, _, _ = agent.update(state, random_batch(jax.random.key(1)), jnp.ones(16))
    expected = 0.25 * flat(state.params, False) + 0.75 * flat(old_target, False)
    np.testing.assert_allclose(flat(state.target_params, False), expected, rtol=1e-6, atol=1e-7)


def test_importance_weights_scale_the_loss():
    agent = build()
    state = agent.init(jax.random.key(0), jnp.zeros(4))
    batch = random_batch(jax.random.key(1))
    _, td, m1 = agent.update(state, batch, jnp.ones(16))
    weights = jnp.linspace(0.0, 1.0, 16)
    _, _, m2 = agent.update(state, batch, weights)
    assert float(m2["loss"]) == pytest.approx(float(jnp.mean(weights * 0.5 * td**2)), rel=1e-5)
    assert float(m1["loss"]) == pytest.approx(float(jnp.mean(0.5 * td**2)), rel=1e-5)


def compiled_flops(fn, *args) -> float:
    """XLA's count of ``fn(*args)``'s floating-point operations, compiled for this backend."""
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    return (analysis[0] if isinstance(analysis, list) else analysis)["flops"]


@pytest.mark.parametrize("distributional", [False, True], ids=["scalar", "categorical"])
def test_double_q_learning_costs_one_forward_pass_more_than_q_learning(distributional):
    """The selector's pass gets no backward pass: Double DQN's gradient costs Q-learning's plus
    one forward pass of the network, not a forward and backward pass over twice the rows."""
    network = NetworkConfig(hidden_sizes=(32, 32), distributional=distributional, num_atoms=11, v_min=-5.0, v_max=5.0)
    batch = random_batch(jax.random.key(1), batch_size=64)
    flops = {}
    for double in (False, True):
        agent = build(AgentConfig(double=double), network)
        state = agent.init(jax.random.key(0), jnp.zeros(4))

        def loss(params, agent=agent, state=state):
            per_sample, _, _ = agent.learner.loss(params, state.target_params, batch, None, state.learner_hyper)
            return per_sample.mean()

        flops[double] = compiled_flops(jax.grad(loss), state.params)
    forward = compiled_flops(lambda params: agent.q_values(params, batch.obs_t), state.params)
    assert forward > 0
    assert flops[True] - flops[False] == pytest.approx(forward, rel=0.1)


@pytest.mark.parametrize(
    "agent_cfg, dueling",
    [
        (AgentConfig(target_update_period=20), False),
        (AgentConfig(double=True, target_update_period=20), False),
        (AgentConfig(double=True, loss="huber", target_update_period=20), True),
    ],
    ids=["dqn", "double", "double-dueling-huber"],
)
def test_chain_mdp_reaches_q_star(agent_cfg, dueling):
    agent = build(agent_cfg, NetworkConfig(hidden_sizes=(64,), dueling=dueling))
    replay = make_replay(capacity=8192, num_envs=1, n_step=1, gamma=GAMMA)
    state = replay.init(np.zeros(NUM_STATES, np.float32))
    add = jax.jit(replay.add)
    for obs, a, r, term, trunc, reset in random_walk_rows(6000, seed=0):
        state = add(
            state,
            obs[None],
            np.array([a]),
            np.array([r], np.float32),
            np.array([term]),
            np.array([trunc]),
            np.array([reset]),
        )

    @functools.partial(jax.jit, static_argnums=2)
    def train(agent_state, key, num_updates):
        def step(s, k):
            s, _, _ = agent.update(s, replay.sample(state, k, 64), jnp.ones(64))
            return s, None

        return jax.lax.scan(step, agent_state, jax.random.split(key, num_updates))[0]

    agent_state = train(agent.init(jax.random.key(0), jnp.zeros(NUM_STATES)), jax.random.key(1), 4000)
    q = np.asarray(agent.q_values(agent_state.params, jnp.asarray(one_hot(np.arange(4)))))
    np.testing.assert_allclose(q, q_star(), rtol=0.05)


@pytest.mark.parametrize(
    "cfg, kwargs, match",
    [
        (AgentConfig, dict(loss="mse"), "loss='mse'.*huber"),
        (AgentConfig, dict(tau=0.0), r"tau=0.0.*\(0.0, 1.0\]"),
        (AgentConfig, dict(target_update_period=0), "target_update_period=0.*>= 1"),
        (OptimizerConfig, dict(name="sgd"), "optimizer='sgd'"),
        (OptimizerConfig, dict(learning_rate=-1.0), "learning_rate=-1.0"),
        (OptimizerConfig, dict(max_grad_norm=0.0), "max_grad_norm=0.0"),
    ],
)
def test_config_errors(cfg, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cfg(**kwargs)


def test_rmsprop_and_clipping_build():
    opt = make_optimizer(name="rmsprop", max_grad_norm=10.0)
    params = jnp.ones(3)
    updates, _ = opt.update(jnp.full(3, 1e6), opt.init(params), params)
    assert np.all(np.isfinite(updates))
    assert isinstance(opt, optax.GradientTransformation)


def test_unravel_inverts_ravel_pytree_for_numpy_and_jax_parameters():
    network = make_network(4, hidden_sizes=(5, 3), dueling=True)
    params = network.init(jax.random.key(0), jnp.zeros((1, 2)))
    flat, _ = ravel_pytree(params)
    shapes = jax.eval_shape(lambda: params)
    for given in (flat, np.asarray(flat)):
        tree = unravel(shapes, given)
        assert jax.tree.structure(tree) == jax.tree.structure(params)
        for leaf, expected in zip(jax.tree.leaves(tree), jax.tree.leaves(params), strict=True):
            assert type(leaf) is type(given)  # numpy in, numpy out: no JAX operation runs
            np.testing.assert_array_equal(leaf, expected)
    traced = jax.jit(lambda f: unravel(shapes, f))(flat)
    np.testing.assert_array_equal(ravel_pytree(traced)[0], flat)


def test_a_learner_that_draws_noise_gets_a_fresh_key_each_update_and_others_none():
    network = make_network(2, hidden_sizes=(8,))
    probe = make_agent(network, make_optimizer())
    base_learner = make_learner("q_learning", probe.q_values)
    base, keys = base_learner.loss, []

    def spy(params, target_params, batch, key, hyper):
        keys.append(key)
        per_sample, priority, metrics = base(params, target_params, batch, None, hyper)
        return per_sample, priority, {**metrics, "noise": jax.random.uniform(key) if key is not None else 0.0}

    for draws_noise in (True, False):
        keys.clear()
        learner = Learner(loss=spy, draws_noise=draws_noise, hyperparameters=base_learner.hyperparameters)
        agent = make_agent(network, make_optimizer(), learner)
        state = agent.init(jax.random.key(0), jnp.zeros(4))
        noise = []
        for i in range(3):
            state, _, metrics = agent.update(state, random_batch(jax.random.key(i)), jnp.ones(16))
            noise.append(float(metrics["noise"]))
        if draws_noise:
            assert len(set(noise)) == 3 and all(key is not None for key in keys)
        else:
            assert keys == [None, None, None] and noise == [0.0, 0.0, 0.0]
