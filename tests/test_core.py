import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from compile_logs import compile_records, logs_compiles_in_every_thread
from flat import flat

from jaxdqn import core as core_lib
from jaxdqn.actors import epsilon_greedy
from jaxdqn.agent import make_agent, make_optimizer
from jaxdqn.agent.networks import make_network
from jaxdqn.host.loop import RowStage
from jaxdqn.kernels.layout import RESET
from jaxdqn.policy import anneal_schedule, beta_schedule
from jaxdqn.replay import make_replay, sum_tree

NUM_ENVS, OBS_DIM, NUM_ACTIONS, BATCH = 2, 3, 3, 8


def make_test_agent(double=True):
    return make_agent(
        make_network(NUM_ACTIONS, hidden_sizes=(16,), dueling=True),
        make_optimizer(learning_rate=1e-2),
        double=double,
        target_update_period=4,
    )


def build(gradient_steps=1, noise_block=16, double=True, n_step=2, prioritized=False, capacity=32, **options):
    agent = make_test_agent(double)
    replay = make_replay(
        capacity=capacity,
        num_envs=NUM_ENVS,
        n_step=n_step,
        gamma=0.9,
        prioritized=prioritized,
        alpha=0.6,
        priority_eps=1e-3,
        sync_every=2,
    )
    return core_lib.make_core(
        agent=agent,
        replay=replay,
        num_envs=NUM_ENVS,
        batch_size=BATCH,
        actor=epsilon_greedy(anneal_schedule("linear", 60), end_e=0.1),
        gradient_steps=gradient_steps,
        noise_block=noise_block,
        beta_fn=beta_schedule(60) if prioritized else None,
        **options,
    )


def host_stream(seeds, steps):
    """Deterministic fake env output per step for the given seed indices: obs [S,E,D],
    reward [S,E], terminated, truncated; seed s's stream does not depend on its batch."""
    rngs = [np.random.default_rng(s) for s in seeds]
    for t in range(steps):
        draws = [
            (r.normal(size=(NUM_ENVS, OBS_DIM)), r.normal(size=NUM_ENVS), r.uniform(size=(2, NUM_ENVS)) < 0.1)
            for r in rngs
        ]
        obs = np.stack([d[0] for d in draws]).astype(np.float32)
        obs[..., 0] = t  # identifies the step
        end = np.stack([d[2] for d in draws], axis=1)
        yield t, obs, np.stack([d[1] for d in draws]).astype(np.float32), end[0], end[1] & ~end[0]


STAGE = 4  # vector steps staged between writes


def run(core, keys, steps=60, train_from=20, seeds=None, host=False):
    """The host step cycle of ``jaxdqn.host.loop`` on a fake env; returns the final state (every row
    written), actions [T,S,E] and the metrics of each update. ``host``: act with ``core.host_q``."""
    num_seeds = keys.shape[0]
    state = core.init(keys, np.zeros(OBS_DIM, np.float32))
    stage = RowStage(num_seeds, STAGE, NUM_ENVS, (OBS_DIM,), np.float32)
    host_q = core.host_q(np.zeros(OBS_DIM, np.float32)) if host else None
    resetting = np.zeros((num_seeds, NUM_ENVS), bool)
    actions, metrics = [], []
    for t, obs, reward, term, trunc in host_stream(seeds or range(num_seeds), steps):
        k = t % core.noise_block
        if k == 0:
            state, noise, scheduled, _ = core.exploration(state, t)
            plan = core.actor.prepare(np.asarray(noise), np.asarray(scheduled), NUM_ACTIONS, np)
        if host_q:
            host_q.bind(state.acting_params)
            a = core.actor.choose(plan, k, host_q(obs), np)
        else:
            a = core.actor.choose(plan, k, np.asarray(core.q_values(state.acting_params, obs)), np)
        actions.append(a)
        if t >= train_from and t % 2 == 0:
            state, m = core.train_step(state, *stage.take(), t + 1)
            metrics.append(jax.tree.map(np.asarray, m))
        # the "env" answers the actions with the stream's reward and flags of this step
        stage.put(obs, a, reward, term, trunc, resetting)
        if stage.full:
            state = core.add_rows(state, *stage.take())
        resetting = term | trunc
    return core.add_rows(state, *stage.take()), np.stack(actions), metrics


def no_rows(num_seeds):
    return RowStage(num_seeds, STAGE, NUM_ENVS, (OBS_DIM,), np.float32).take()


def test_staged_rows_follow_the_env():
    core = build()
    state, actions, _ = run(core, core_lib.seed_keys(0, 1), steps=20, train_from=100)
    stream = list(host_stream([0], 20))
    replay = state.replay
    assert int(replay.count[0]) == 20
    for t in range(20):
        _, obs, reward, _, _ = stream[t]
        np.testing.assert_array_equal(replay.obs[0, t], obs[0])
        np.testing.assert_array_equal(replay.action[0, t], actions[t, 0])
        np.testing.assert_array_equal(replay.reward[0, t], reward[0])  # answer to action t
        ended_before = stream[t - 1][3][0] | stream[t - 1][4][0] if t > 0 else np.zeros(NUM_ENVS, bool)
        np.testing.assert_array_equal((np.asarray(replay.flags[0, t]) & RESET) > 0, ended_before)


def test_mark_newest_reset_marks_only_the_newest_row_of_every_env():
    core = build()
    state, _, _ = run(core, core_lib.seed_keys(0, 2), steps=10, train_from=100)
    before = np.asarray(state.replay.flags)
    after = np.asarray(core.mark_newest_reset(state).replay.flags)
    assert np.all(after[:, 9] & RESET)
    np.testing.assert_array_equal(after[:, :9], before[:, :9])


@pytest.mark.parametrize("prioritized", [pytest.param(False, marks=pytest.mark.slow), True])
def test_vmapped_seed_equals_seed_run_alone_and_seeds_differ(prioritized):
    core = build(prioritized=prioritized)
    batched, actions, _ = run(core, core_lib.seed_keys(7, 3))
    alone, actions_alone, _ = run(core, core_lib.seed_keys(7, 1, first=2), seeds=[2])
    np.testing.assert_array_equal(actions[:, 2], actions_alone[:, 0])
    np.testing.assert_allclose(flat(batched.agent.params)[2], flat(alone.agent.params)[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(jax.random.key_data(batched.noise_key[2]), jax.random.key_data(alone.noise_key[0]))
    assert not np.allclose(flat(batched.agent.params)[0], flat(batched.agent.params)[1])
    assert not np.array_equal(actions[:, 0], actions[:, 1])


def test_host_acting_takes_the_device_actions():
    core = build()
    assert core.host_q is not None  # an MLP with a dueling head
    keys = core_lib.seed_keys(5, 3)
    device, actions_device, metrics_device = run(core, keys)
    host, actions_host, metrics_host = run(core, keys, host=True)
    np.testing.assert_array_equal(actions_host, actions_device)
    np.testing.assert_array_equal(flat(host.agent.params), flat(device.agent.params))
    assert len(metrics_host) == len(metrics_device) > 0


ENTRY_POINTS = ("q_values_member", "learn", "extend", "exploration_member", "init_member")


@pytest.mark.parametrize("prioritized", [False, True])
def test_entry_points_compile_once(caplog, prioritized):
    core = build(gradient_steps=2, prioritized=prioritized)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        run(core, core_lib.seed_keys(0, 2), steps=40, train_from=10)  # many calls of every entry point
    compiles = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    counts = {name: sum(f"Compiling {name}" in m or f"jit({name})" in m for m in compiles) for name in ENTRY_POINTS}
    assert counts["q_values_member"] == counts["learn"] == counts["extend"] == counts["exploration_member"] == 1, counts
    assert max(counts.values()) == 1, counts


@pytest.mark.parametrize("prioritized", [False, True])
def test_compile_ahead_makes_the_programs_train_step_and_evaluation_run(caplog, prioritized):
    core = build(prioritized=prioritized)
    keys = core_lib.seed_keys(0, 2)
    init_args = (keys, np.zeros(OBS_DIM, np.float32))
    eval_obs = jax.ShapeDtypeStruct((2, 5, OBS_DIM), np.float32)
    with logs_compiles_in_every_thread(), caplog.at_level(logging.WARNING):
        core.compile_ahead(init_args, RowStage(2, STAGE, NUM_ENVS, (OBS_DIM,), np.float32).spec(), eval_obs)
        run(core, keys, steps=30, train_from=10)
        state = core.init(*init_args)
        core.greedy_actions(state.agent.params, np.zeros(eval_obs.shape, np.float32))
    for name in ("learn", "greedy_member"):  # each compiled ahead, and only then
        records = compile_records(caplog, name)
        assert [r.threadName for r in records] == [core_lib.COMPILE_AHEAD_THREAD], [r.getMessage() for r in records]


def test_compile_ahead_failures_surface_at_the_first_train_step():
    core = build()
    keys = core_lib.seed_keys(0, 1)
    wrong_rows = RowStage(1, STAGE, NUM_ENVS, (OBS_DIM + 1,), np.float32).spec()  # obs of the wrong width
    core.compile_ahead((keys, np.zeros(OBS_DIM, np.float32)), wrong_rows)
    state = core.init(keys, np.zeros(OBS_DIM, np.float32))
    with pytest.raises(ValueError, match=r"Incompatible (types|shapes) for broadcasting"):
        core.train_step(state, *no_rows(1), 1)
    core.train_step(state, *no_rows(1), 1)  # the error was handed over once; the real rows compile


def test_log_compiles_sees_a_real_recompile(caplog):
    # Guard for the test above: a new shape does show up as a compile of the entry point.
    core = build()
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        core.init(core_lib.seed_keys(0, 1), np.zeros(OBS_DIM, np.float32))
        core.init(core_lib.seed_keys(0, 3), np.zeros(OBS_DIM, np.float32))
    assert sum("init_member" in r.getMessage() for r in caplog.records) >= 2


def test_train_step_learns_and_reports_per_seed_metrics():
    core = build(gradient_steps=3)
    state, _, metrics = run(core, core_lib.seed_keys(1, 2))
    assert metrics and all(v.shape == (2,) for v in metrics[-1].values())
    assert np.all(state.agent.step == 3 * len(metrics))
    assert np.all(np.isfinite(metrics[-1]["loss"]))


def test_exploration_draws_a_new_block_with_the_schedules_epsilons():
    core = build()
    state = core.init(core_lib.seed_keys(0, 2), np.zeros(OBS_DIM, np.float32))
    state, first, epsilon, no_network_noise = core.exploration(state, 0)
    state, second, later, _ = core.exploration(state, 16)
    assert no_network_noise is None  # no noisy layers
    first, second = np.asarray(first), np.asarray(second)
    assert first.shape == second.shape == (2, 16, NUM_ENVS, 2) and not np.array_equal(first, second)
    assert min(first.min(), second.min()) >= 0.0 and max(first.max(), second.max()) < 1.0
    schedule = anneal_schedule("linear", 60)
    expected = [float(schedule(t, 1.0, 0.1, 0.5)) for t in range(32)]
    np.testing.assert_allclose(np.concatenate([epsilon[0], later[0]]), expected, rtol=1e-6)
    np.testing.assert_array_equal(epsilon[0], epsilon[1])  # one setting: the same schedule


@pytest.mark.parametrize("prioritized", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_actor_and_learner_on_two_devices_equal_one_device(prioritized):
    assert len(jax.devices()) >= 2, "conftest sets jax_num_cpu_devices=2"
    keys = core_lib.seed_keys(4, 2)
    one, actions_one, metrics_one = run(build(prioritized=prioritized), keys)
    two_core = build(
        actor_placement=jax.devices()[0],
        learner_placement=jax.devices()[1],
        prioritized=prioritized,
        host_acting=False,  # device acting: the acting parameters follow the actor
    )
    two, actions_two, metrics_two = run(two_core, keys)
    assert {d for leaf in jax.tree.leaves(two.agent.params) for d in leaf.devices()} == two.replay.obs.devices()
    assert two.replay.obs.devices() == {jax.devices()[1]}
    assert {d for leaf in jax.tree.leaves(two.acting_params) for d in leaf.devices()} == {jax.devices()[0]}
    np.testing.assert_array_equal(actions_one, actions_two)
    np.testing.assert_allclose(flat(one.agent.params), flat(two.agent.params), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(metrics_one[-1]["loss"], metrics_two[-1]["loss"], rtol=1e-6)


def test_acting_uses_the_parameters_from_before_the_latest_update():
    core = build()
    state, _, _ = run(core, core_lib.seed_keys(0, 1), steps=12, train_from=100)
    before = flat(state.agent.params)
    state, _ = core.train_step(state, *no_rows(1), 12)
    np.testing.assert_array_equal(flat(state.acting_params), before)
    after_first = flat(state.agent.params)
    assert not np.array_equal(after_first, before)
    state, _ = core.train_step(state, *no_rows(1), 12)
    np.testing.assert_array_equal(flat(state.acting_params), after_first)


def leaf_values(state, seed):
    tree = jax.tree.map(lambda x: x[seed], state.replay.priorities)
    return np.asarray(sum_tree.get(tree, jnp.arange(tree.capacity)))


def test_train_step_writes_the_previous_updates_td_errors_into_the_priorities():
    core = build(prioritized=True, capacity=128, gradient_steps=2)
    state, _, _ = run(core, core_lib.seed_keys(2, 2), steps=40, train_from=20)
    pending = jax.tree.map(np.asarray, state.pending_td)
    assert np.isfinite(pending.td).all() and pending.td.shape == (2, 2, BATCH)
    state, _ = core.train_step(state, *no_rows(2), 40)  # no rows were added: the sync changes nothing
    for seed in range(2):
        expected = leaf_values(state, seed)
        index, td = pending.index[seed].ravel(), pending.td[seed].ravel()
        fresh = (np.abs(td) + 1e-3) ** 0.6
        reference = np.zeros_like(expected)
        reference[index] = fresh  # numpy's fancy assignment: the last occurrence wins
        np.testing.assert_allclose(expected[index], reference[index], rtol=1e-5)
        assert float(state.replay.max_priority[seed]) >= fresh.max() * (1 - 1e-6)


def test_nan_td_errors_are_counted_and_never_reach_the_priorities():
    core = build(prioritized=True, capacity=128)
    state, _, _ = run(core, core_lib.seed_keys(3, 2), steps=30, train_from=20)
    params = jax.tree.map(
        lambda leaf: leaf.at[1].set(jnp.nan), state.agent.params
    )  # seed 1 breaks; seed 0 is untouched
    state = state._replace(agent=state.agent._replace(params=params))
    state, metrics = core.train_step(state, *no_rows(2), 30)
    assert metrics["td_nonfinite"].tolist() == [0, BATCH]
    before = leaf_values(state, 1)
    state, _ = core.train_step(state, *no_rows(2), 30)  # writes the NaN errors of seed 1: they are skipped
    np.testing.assert_array_equal(leaf_values(state, 1), before)
    assert np.isfinite(leaf_values(state, 0)).all() and np.isfinite(np.asarray(state.replay.max_priority)).all()


def test_sharded_members_run_the_replay_kernels_on_their_own_devices():
    sharding = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.array(jax.devices()[:2]), ("members",)), jax.sharding.PartitionSpec("members")
    )
    replay = make_replay(capacity=32, num_envs=2, n_step=2, prioritized=True)
    obs = np.arange(12, dtype=np.float32).reshape(2, 6)
    states = jax.vmap(lambda _: replay.init(np.zeros(6, np.float32)))(jnp.arange(4))
    add = jax.vmap(lambda s: replay.add(s, obs, jnp.zeros(2), jnp.ones(2), *(jnp.zeros(2, bool),) * 3))
    for _ in range(5):
        states = add(states)
    states = jax.device_put(jax.vmap(replay.sync)(states), sharding)
    keys = jax.device_put(jax.random.split(jax.random.key(0), 4), sharding)

    def draw(states, keys, *unused):  # the signature of core's learn: 7 member arguments, 3 shared
        return jax.vmap(lambda s, k: replay.sample(s, k, 8).obs_tm1)(states, keys)

    operands = (states, keys, None, None, None, None, None, np.int32(0), np.int32(0), np.bool_(False))
    gathered = jax.jit(draw).lower(*operands).compile().as_text()
    assert "all-gather" in gathered  # XLA cannot partition a custom call
    per_device = jax.jit(core_lib.per_shard(draw, sharding))
    assert "all-gather" not in per_device.lower(*operands).compile().as_text()
    np.testing.assert_array_equal(np.asarray(per_device(*operands)), np.asarray(jax.jit(draw)(*operands)))
