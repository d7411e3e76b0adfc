"""The exploration menu: Boltzmann and value-noise draws follow their distributions, the numpy
and jnp forms take the same actions for the same random numbers, the schedules and the config
checks; and the two ablations (no target network, no replay) on the chain MDP."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.stats
from chain import GAMMA, NUM_STATES, one_hot, q_star, random_walk_rows
from flat import flat

from jaxdqn import policy
from jaxdqn.actors import act, make_actor
from jaxdqn.agent import make_agent, make_optimizer
from jaxdqn.agent.networks import make_network
from jaxdqn.builder import build_core, fields_of
from jaxdqn.config import (
    AgentConfig,
    ExplorationConfig,
    TrainConfig,
)
from jaxdqn.host.sweeps import grid
from jaxdqn.host.training import member_field
from jaxdqn.replay import make_replay

Q = np.array([1.0, 0.2, 0.9, -0.5], np.float32)
DRAWS = 200_000


def softmax(q, temperature):
    w = np.exp((q - q.max()) / temperature)
    return w / w.sum()


def value_noise_probabilities(q, eta):
    """``P(argmax_a (q_a + eta z_a) = a)`` by quadrature: ``int phi(x) prod_{b != a}
    Phi((q_a - q_b) / eta + x) dx``."""

    def p(a):
        others = np.delete(q, a)
        integrand = lambda x: scipy.stats.norm.pdf(x) * np.prod(scipy.stats.norm.cdf((q[a] - others) / eta + x))
        return scipy.integrate.quad(integrand, -10, 10)[0]

    return np.array([p(a) for a in range(len(q))])


def assert_follows(actions, probabilities):
    """A chi-square goodness-of-fit test of the action counts (p > 1e-3)."""
    counts = np.bincount(actions, minlength=len(probabilities))
    assert counts.sum() == len(actions)
    result = scipy.stats.chisquare(counts, probabilities * len(actions))
    assert result.pvalue > 1e-3, (counts / len(actions), probabilities)


@pytest.mark.parametrize("temperature", [0.1, 0.5, 2.0])
def test_boltzmann_draws_follow_the_softmax_probabilities(temperature):
    u = np.random.default_rng(0).uniform(size=DRAWS).astype(np.float32)
    q = np.broadcast_to(Q, (DRAWS, 4))
    actions = policy.boltzmann(q, np.float32(temperature), u, np)
    assert actions.dtype == np.int32
    assert_follows(actions, softmax(Q.astype(np.float64), temperature))


def test_boltzmann_is_greedy_at_temperature_zero_and_uniform_among_ties():
    u = np.random.default_rng(1).uniform(size=DRAWS).astype(np.float32)
    q = np.broadcast_to(Q, (DRAWS, 4))
    np.testing.assert_array_equal(policy.boltzmann(q, np.float32(0.0), u, np), 0)
    tied = np.broadcast_to(np.array([1.0, 3.0, 3.0, 0.0], np.float32), (DRAWS, 4))
    assert_follows(policy.boltzmann(tied, np.float32(0.0), u, np), np.array([0.0, 0.5, 0.5, 0.0]) + 1e-12)
    assert_follows(policy.boltzmann(q, np.float32(1e4), u, np), np.full(4, 0.25))  # hot: near uniform


@pytest.mark.parametrize("eta", [0.3, 1.0])
def test_value_noise_draws_follow_their_gaussian_argmax_probabilities(eta):
    z = np.random.default_rng(2).standard_normal((DRAWS, 4)).astype(np.float32)
    actions = policy.value_noise(np.broadcast_to(Q, (DRAWS, 4)), np.float32(eta), z, np)
    probabilities = value_noise_probabilities(Q.astype(np.float64), eta)
    np.testing.assert_allclose(probabilities.sum(), 1.0, atol=1e-6)
    assert_follows(actions, probabilities)
    np.testing.assert_array_equal(policy.value_noise(np.broadcast_to(Q, (DRAWS, 4)), np.float32(0.0), z, np), 0)


@pytest.mark.parametrize("name", ["boltzmann", "value-noise", "epsilon-greedy"])
def test_host_and_device_forms_of_each_actor_take_the_same_actions(name):
    """The block of numbers the core draws (``Actor.draw``), one member's schedule value each;
    numpy (the host's acting path) and jitted jnp agree action for action."""
    actor = make_actor(name, 100, 5)
    members, steps, envs = 3, 64, 8
    noise = np.asarray(actor.draw(jax.random.key(0), (members, steps, envs, actor.noise_width)))
    values = np.random.default_rng(3).uniform(0.0, 2.0, (members, steps)).astype(np.float32)
    q = np.random.default_rng(4).normal(size=(members, steps, envs, 5)).astype(np.float32)
    plan = actor.prepare(noise, values, 5, np)
    jitted = jax.jit(lambda q, n, v: act(actor, q, n, v))
    for k in range(steps):
        on_host = actor.choose(plan, k, q[:, k], np)
        assert on_host.dtype == np.int32 and on_host.shape == (members, envs)
        np.testing.assert_array_equal(on_host, act(actor, q[:, k], noise[:, k], values[:, k], xp=np))
        np.testing.assert_array_equal(on_host, np.asarray(jitted(q[:, k], noise[:, k], values[:, k])))


def test_each_actor_draws_its_own_kind_of_noise_and_names_its_value():
    shape = (2, 4096, 1)
    boltzmann = make_actor("boltzmann", 100, 3)
    noisy = make_actor("value-noise", 100, 3)
    assert (boltzmann.noise_width, boltzmann.value_name) == (1, "temperature")
    assert (noisy.noise_width, noisy.value_name) == (3, "eta")
    uniforms = np.asarray(boltzmann.draw(jax.random.key(1), (*shape, 1)))
    normals = np.asarray(noisy.draw(jax.random.key(1), (*shape, 3)))
    assert uniforms.min() >= 0.0 and uniforms.max() < 1.0
    assert abs(normals.mean()) < 0.03 and abs(normals.std() - 1.0) < 0.03 and normals.min() < -2.5
    assert boltzmann.needs_q(boltzmann.prepare(uniforms, np.ones((2, 4096), np.float32), 3, np)).all()


@pytest.mark.parametrize(
    "name, start, end, fields",
    [
        ("boltzmann", 2.0, 0.02, ("start_temperature", "end_temperature")),
        ("value-noise", 1.5, 0.1, ("start_eta", "end_eta")),
    ],
)
def test_each_schedule_anneals_its_own_hyperparameters(name, start, end, fields):
    actor = make_actor(name, 100, 2, schedule="exponential")
    assert set(actor.hyperparameters) == {*fields, "exploration_fraction"}  # what it reads, nothing else
    hyper = {**dict(zip(fields, (start, end))), "exploration_fraction": 0.5}
    values = np.asarray(actor.schedule(jnp.array([0, 25, 50, 99]), hyper))
    np.testing.assert_allclose(values, [start, np.sqrt(start * end), end, end], rtol=1e-5)


def test_every_schedule_value_can_vary_across_a_sweep():
    settings = grid(["start_temperature=1,0.5", "explore.end_eta=0.1", "count_beta=0,0.2"])
    assert len(settings) == 4 and settings[1] == {"start_temperature": 1.0, "end_eta": 0.1, "count_beta": 0.2}
    cfg = TrainConfig(explore=ExplorationConfig(policy="boltzmann", start_temperature=0.7, count_beta=0.3))
    assert build_core(cfg, 2, obs_shape=(4,)).actor.hyperparameters["start_temperature"] == 0.7
    beta = member_field(cfg, [{}], "explore", "count_beta")
    np.testing.assert_array_equal(beta, np.full(cfg.num_seeds, 0.3, np.float32))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ExplorationConfig(start_temperature=-1.0), r"start_temperature=-1.0 is invalid: must be a finite"),
        (lambda: ExplorationConfig(end_eta=float("nan")), r"end_eta=nan is invalid: must be a finite"),
        (
            lambda: ExplorationConfig(policy="boltzmann", schedule="exponential", end_temperature=0.0),
            r"end_temperature=0.0 is invalid: an exponential schedule needs start_temperature and end_temperature > 0",
        ),
        (lambda: ExplorationConfig(count_beta=-0.1), r"count_beta=-0.1 is invalid: must be a finite number in \[0.0"),
        (lambda: ExplorationConfig(count_bits=65), r"count_bits=65 is invalid: must be at most 64"),
        (lambda: ExplorationConfig(count_bits=0), r"count_bits=0 is invalid: must be an integer >= 1"),
        (
            lambda: make_replay(capacity=8, num_envs=1, mode="latest", prioritized=True),
            r"mode='latest' is invalid: it does not read priorities, so it cannot be combined with prioritized=True",
        ),
        (lambda: AgentConfig(target_network=1), r"target_network=1 must be a bool"),
    ],
)
def test_bad_exploration_and_ablation_settings_are_refused_by_name(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_an_exponential_schedule_only_checks_the_policy_it_schedules():
    ExplorationConfig(policy="boltzmann", schedule="exponential", start_eta=0.0, end_eta=0.0)  # eta unused


def chain_agent(agent_cfg):
    network = make_network(2, hidden_sizes=(64,))
    return make_agent(network, make_optimizer(learning_rate=1e-3), **fields_of(agent_cfg))


def test_without_a_target_network_the_bootstrap_is_the_online_network_before_the_update():
    """The target after each update is the online network, so the next loss bootstraps from the
    parameters it starts from; the loss equals one with target_params = params."""
    agent = chain_agent(AgentConfig(target_network=False, target_update_period=1000))
    state = agent.init(jax.random.key(0), jnp.zeros(NUM_STATES))
    replay = make_replay(capacity=256, num_envs=1, gamma=GAMMA)
    rows, add = replay.init(np.zeros(NUM_STATES, np.float32)), jax.jit(replay.add)
    for obs, a, r, term, trunc, reset in random_walk_rows(200, seed=1):
        flags = (np.array([term]), np.array([trunc]), np.array([reset]))
        rows = add(rows, obs[None], np.array([a]), np.array([r], np.float32), *flags)
    batch = replay.sample(rows, jax.random.key(2), 32)
    loss, update = jax.jit(agent.learner.loss), jax.jit(agent.update)
    for _ in range(3):
        before = state.params
        expected = loss(before, before, batch, None, state.learner_hyper)[0]
        state, _, metrics = update(state, batch, jnp.ones(32))
        np.testing.assert_array_equal(flat(state.target_params, False), flat(state.params, False))
        np.testing.assert_allclose(float(metrics["loss"]), float(jnp.mean(expected)), rtol=1e-6)


def online_chain_run(agent_cfg, mode, batch_size, steps=8000):
    """DQN on the chain's random walk, one row added and one update per step, batches drawn in
    ``mode`` (``latest``: the newest ``batch_size`` transitions only); the learned Q of the
    four non-terminal states."""
    agent = chain_agent(agent_cfg)
    replay = make_replay(capacity=2048, num_envs=1, gamma=GAMMA, mode=mode)
    columns = list(zip(*random_walk_rows(steps, seed=0), strict=True))
    obs, action, reward, terminated, truncated, reset = (np.asarray(c) for c in columns)
    rows = (obs[:, None], action[:, None], reward[:, None].astype(np.float32), terminated[:, None], truncated[:, None])
    rows = (*rows, reset[:, None])

    @functools.partial(jax.jit)
    def run(agent_state, replay_state, keys):
        def step(carry, xs):
            agent_state, replay_state = carry
            key, *row = xs
            replay_state = replay.add(replay_state, *row)
            batch = replay.sample(replay_state, key, batch_size)
            ready = replay_state.count > batch_size  # learning starts with a full batch
            updated, _, _ = agent.update(agent_state, batch, batch.weight)
            agent_state = jax.tree.map(lambda new, old: jnp.where(ready, new, old), updated, agent_state)
            return (agent_state, replay_state), None

        return jax.lax.scan(step, (agent_state, replay_state), (keys, *rows))[0]

    start = agent.init(jax.random.key(0), jnp.zeros(NUM_STATES))
    keys = jax.random.split(jax.random.key(1), steps)
    agent_state, _ = run(start, replay.init(np.zeros(NUM_STATES, np.float32)), keys)
    return np.asarray(agent.q_values(agent_state.params, jnp.asarray(one_hot(np.arange(4)))))


@pytest.mark.parametrize(
    "agent_cfg, mode",
    [
        (AgentConfig(target_update_period=50), "uniform"),
        (AgentConfig(target_network=False), "uniform"),
        (AgentConfig(target_update_period=50), "latest"),
        (AgentConfig(target_network=False), "latest"),
    ],
    ids=["DQN", "DQN-TN", "DQN-ER", "DQN-TN-ER"],
)
def test_the_ablations_still_reach_q_star_on_the_chain_mdp(agent_cfg, mode):
    """On the chain (deterministic, a few states) neither a target network nor replay is needed:
    every ablation converges to Q*, trained online on the random walk's rows. Without a target
    network, uniform replay keeps oscillating about Q* for longer (6% off at 8,000 steps on one
    CPU, 0.1-1% from 24,000 on), hence the long run."""
    np.testing.assert_allclose(online_chain_run(agent_cfg, mode, batch_size=16, steps=24_000), q_star(), rtol=0.05)


def test_latest_batches_are_the_newest_transitions_of_every_env():
    replay = make_replay(capacity=16, num_envs=2, mode="latest")
    state = replay.init(np.zeros(1, np.float32))
    for t in range(10):
        reset = np.array([t == 5, False])  # env 0's row 5 is a reset row
        state = replay.add(state, np.full((2, 1), t, np.float32), np.zeros(2, np.int32), np.zeros(2, np.float32),
                           np.zeros(2, bool), np.zeros(2, bool), reset)  # fmt: skip
    batch = replay.sample(state, jax.random.key(0), 8)
    # rows 8 down to 5 of both envs (row 9, the newest, has no successor yet)
    np.testing.assert_array_equal(np.asarray(batch.obs_tm1[:, 0]), [8, 8, 7, 7, 6, 6, 5, 5])
    np.testing.assert_array_equal(np.asarray(batch.weight), [1, 1, 1, 1, 1, 1, 0, 1])  # the reset row weighs 0
    valid = np.asarray(batch.weight) > 0
    np.testing.assert_array_equal(np.asarray(batch.obs_t[valid, 0]), np.array([9, 9, 8, 8, 7, 7, 6, 6])[valid])
    again = replay.sample(state, jax.random.key(1), 8)
    np.testing.assert_array_equal(np.asarray(again.index), np.asarray(batch.index))  # no randomness
