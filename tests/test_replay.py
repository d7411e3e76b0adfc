"""Replay oracles: a numpy reference over the time-ordered rows each env wrote."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxdqn.kernels.layout import RESET
from jaxdqn.replay import make_replay
from jaxdqn.replay.samplers import CANDIDATES


def fill(capacity, num_envs, steps, n_step=1, gamma=0.9, p_end=0.15, seed=0, after_add=None, **replay_kwargs):
    """Write ``steps`` rows per env of a random episode stream; return state and host history.

    Observation ``[t, env]`` identifies the row. After a terminated/truncated row the next row is
    a reset row (NEXT_STEP autoreset), exactly as the core writes them. ``after_add(replay, state,
    t)`` may return a new state after each write (e.g. a priority sync).
    """
    rng = np.random.default_rng(seed)
    replay = make_replay(capacity=capacity, num_envs=num_envs, n_step=n_step, gamma=gamma, **replay_kwargs)
    state = replay.init(np.zeros(2, np.float32))
    add = jax.jit(replay.add)
    history = []
    reset = np.zeros(num_envs, bool)
    for t in range(steps):
        obs = np.stack([np.full(num_envs, t), np.arange(num_envs)], axis=1).astype(np.float32)
        action = rng.integers(0, 3, num_envs).astype(np.int32)
        reward = rng.normal(size=num_envs).astype(np.float32)
        end = rng.uniform(size=(2, num_envs)) < p_end
        term, trunc = end[0] & ~reset, end[1] & ~end[0] & ~reset
        state = add(state, obs, action, reward, term, trunc, reset)
        if after_add is not None:
            state = after_add(replay, state, t)
        history.append(dict(obs=obs, action=action, reward=reward, term=term, trunc=trunc, reset=reset))
        reset = term | trunc
    return replay, state, history


def reference(history, capacity, n_step, gamma, t, env):
    """(valid, G, discount, bootstrap time) of the window starting at time t for env."""
    count = len(history)
    newest = count - 1
    if t < max(0, count - capacity) or t >= newest or history[t]["reset"][env]:
        return False, None, None, None
    ret, disc, k = 0.0, 1.0, 0
    for j in range(n_step):
        if t + j >= newest:  # the row needs a written successor
            break
        row = history[t + j]
        if row["reset"][env]:  # a RESET row is never part of a window
            break
        ret += disc * row["reward"][env]
        k = j + 1
        if row["term"][env]:
            disc = 0.0
            break
        disc *= gamma
        if row["trunc"][env]:
            break
    return True, ret, disc, t + k


def test_add_wraps_and_size_saturates():
    replay, state, _ = fill(capacity=5, num_envs=2, steps=12, p_end=0.0)
    assert int(state.count) == 12
    # Slots hold the last 5 rows: times 10, 11 in slots 0, 1 and times 7, 8, 9 in slots 2..4.
    np.testing.assert_array_equal(state.obs[:, 0, 0], [10, 11, 7, 8, 9])
    np.testing.assert_array_equal(state.obs[:, 1, 1], [1, 1, 1, 1, 1])
    valid = np.asarray(replay.valid_mask(state))
    # Every slot but the newest (slot 1, time 11: no successor yet) can start a transition.
    np.testing.assert_array_equal(valid[:, 0], [True, False, True, True, True])

    replay, state, _ = fill(capacity=5, num_envs=1, steps=3, p_end=0.0)
    np.testing.assert_array_equal(np.asarray(replay.valid_mask(state))[:, 0], [True, True, False, False, False])


def test_observation_dtype_is_kept():
    replay = make_replay(capacity=4, num_envs=1)
    state = replay.init(np.zeros((2, 2), np.uint8))
    assert state.obs.dtype == jnp.uint8 and state.obs.shape == (4, 1, 2, 2)
    state = replay.add(
        state,
        np.full((1, 2, 2), 200, np.uint8),
        np.zeros(1),
        np.zeros(1),
        np.zeros(1, bool),
        np.zeros(1, bool),
        np.zeros(1, bool),
    )
    assert state.obs.dtype == jnp.uint8 and int(state.obs[0, 0, 0, 0]) == 200


@pytest.mark.parametrize("prioritized", [False, True])
@pytest.mark.parametrize(
    "capacity, num_envs, steps, n_step", [(7, 1, 5, 1), (7, 3, 40, 3), (16, 2, 50, 4), (32, 4, 20, 5)]
)
def test_samples_match_numpy_reference(capacity, num_envs, steps, n_step, prioritized):
    gamma = 0.9
    replay, state, history = fill(
        capacity, num_envs, steps, n_step=n_step, gamma=gamma, seed=steps, prioritized=prioritized
    )
    if prioritized:
        state = replay.sync(state)
    batch = jax.jit(replay.sample, static_argnums=2)(state, jax.random.key(1), 1500)
    count = len(history)
    seen = set()
    if not prioritized:  # a draw finds no valid row w.p. at most (share of invalid rows) ** CANDIDATES
        invalid = 1.0 - float(np.asarray(replay.valid_mask(state)).mean())
        assert float(batch.weight.sum()) >= 1500 * (1.0 - invalid**CANDIDATES) - 4
    else:  # the tree is the valid mask: every prioritised draw finds a row
        assert (np.asarray(batch.weight) > 0).all()
    for b in range(1500):
        if batch.weight[b] == 0:
            continue
        t, env = int(batch.obs_tm1[b, 0]), int(batch.obs_tm1[b, 1])
        slot, e = divmod(int(batch.index[b]), num_envs)
        assert e == env and t % capacity == slot
        valid, ret, disc, boot = reference(history, capacity, n_step, gamma, t, env)
        assert valid, f"sampled invalid row t={t} env={env}"
        assert int(batch.a_tm1[b]) == history[t]["action"][env]
        assert float(batch.r_t[b]) == pytest.approx(ret, abs=1e-5)
        assert float(batch.discount_t[b]) == pytest.approx(disc, abs=1e-6)
        if disc > 0:  # the bootstrap observation matters only when it is used
            assert int(batch.obs_t[b, 0]) == boot
            assert boot <= count - 1  # never past the newest written row
        seen.add((t, env))
    expected = {
        (t, e) for t in range(count) for e in range(num_envs) if reference(history, capacity, n_step, gamma, t, e)[0]
    }
    assert seen == expected  # every valid row is reachable, nothing else is


def test_sampling_is_uniform_over_valid_rows():
    replay, state, _ = fill(capacity=8, num_envs=2, steps=30, p_end=0.2)
    valid = np.asarray(replay.valid_mask(state)).reshape(-1)
    batch = jax.jit(replay.sample, static_argnums=2)(state, jax.random.key(3), 200_000)
    # a draw finds no valid row w.p. q ** CANDIDATES for the share q of invalid rows among the
    # candidates (rows with a successor), at most the share among all rows
    invalid = 1.0 - float(valid.mean())
    assert 1.0 - invalid**CANDIDATES - 5e-4 <= float(batch.weight.mean()) < 1.0
    counts = np.bincount(np.asarray(batch.index)[np.asarray(batch.weight) > 0], minlength=valid.size)
    assert counts[~valid].sum() == 0
    freq = counts[valid] / counts.sum()
    np.testing.assert_allclose(freq, 1.0 / valid.sum(), rtol=0.05)


def test_window_cut_at_termination_and_bootstrap_at_truncation():
    # Hand-made stream for one env: t0 r=1, t1 r=2 terminated, t2 reset, t3 r=4 truncated,
    # t4 reset (final obs of that episode), t5 r=6, t6 newest.
    replay = make_replay(capacity=16, num_envs=1, n_step=3, gamma=0.5)
    state = replay.init(np.zeros(2, np.float32))
    rows = [
        (1, False, False, False),
        (2, True, False, False),
        (0, False, False, True),
        (4, False, True, False),
        (0, False, False, True),
        (6, False, False, False),
        (0, False, False, False),
    ]
    for t, (r, term, trunc, reset) in enumerate(rows):
        state = replay.add(
            state,
            np.array([[t, 0]], np.float32),
            np.zeros(1),
            np.array([r], np.float32),
            np.array([term]),
            np.array([trunc]),
            np.array([reset]),
        )
    batch = replay.sample(state, jax.random.key(0), 512)
    by_time = {
        int(o): (float(r), float(d), int(ot))
        for o, r, d, ot, m in zip(batch.obs_tm1[:, 0], batch.r_t, batch.discount_t, batch.obs_t[:, 0], batch.weight)
        if m > 0
    }
    assert set(by_time) == {0, 1, 3, 5}  # reset rows and the newest row are never starts
    assert by_time[0][:2] == pytest.approx((1 + 0.5 * 2, 0.0))  # cut at the termination
    assert by_time[1][:2] == pytest.approx((2, 0.0))
    assert by_time[3] == pytest.approx((4, 0.5, 4))  # truncation bootstraps from final obs (t4)
    assert by_time[5] == pytest.approx((6, 0.5, 6))  # shortened by the newest row, not crossed
    assert int(state.flags[2, 0]) & RESET


def test_window_stops_before_a_reset_row_inside_an_episode():
    # A run resumed without env state marks the step it lost RESET with no episode end before it:
    # t0 r=1, t1 r=2, t2 RESET (lost step), t3 r=4 (new episode), t4 newest.
    replay = make_replay(capacity=16, num_envs=1, n_step=3, gamma=0.5)
    state = replay.init(np.zeros(2, np.float32))
    for t, (r, reset) in enumerate([(1, False), (2, False), (99, True), (4, False), (0, False)]):
        no = np.array([False])
        state = replay.add(
            state, np.array([[t, 0]], np.float32), np.zeros(1), np.array([r], np.float32), no, no, np.array([reset])
        )
    batch = replay.sample(state, jax.random.key(0), 256)
    by_time = {
        int(o): (float(r), float(d), int(ot))
        for o, r, d, ot, m in zip(batch.obs_tm1[:, 0], batch.r_t, batch.discount_t, batch.obs_t[:, 0], batch.weight)
        if m > 0
    }
    assert set(by_time) == {0, 1, 3}
    assert by_time[0] == pytest.approx((1 + 0.5 * 2, 0.25, 2))  # bootstraps from the RESET row's obs
    assert by_time[1] == pytest.approx((2, 0.5, 2))
    assert by_time[3] == pytest.approx((4, 0.5, 4))


def test_n_step_one_is_one_step():
    replay, state, history = fill(capacity=10, num_envs=2, steps=25, n_step=1, gamma=0.8)
    batch = replay.sample(state, jax.random.key(5), 256)
    for b in range(256):
        t, env = int(batch.obs_tm1[b, 0]), int(batch.obs_tm1[b, 1])
        row = history[t]
        assert float(batch.r_t[b]) == pytest.approx(row["reward"][env])
        assert float(batch.discount_t[b]) == pytest.approx(0.0 if row["term"][env] else 0.8)
        assert int(batch.obs_t[b, 0]) == t + 1


def test_make_replay_rejects_n_step_at_capacity():
    with pytest.raises(ValueError, match="n_step=4 must be smaller than capacity=4"):
        make_replay(capacity=4, num_envs=1, n_step=4)


@settings(max_examples=10, deadline=None, derandomize=True)
@given(
    steps=st.integers(2, 60),
    p_end=st.floats(0.0, 0.6),
    seed=st.integers(0, 2**16),
    prioritized=st.booleans(),
)
def test_any_episode_stream_samples_its_numpy_reference_windows(steps, p_end, seed, prioritized):
    """Windows over wrapped rings, back-to-back episode ends and reset rows, whatever the stream
    (one shape, so one compilation for every example)."""
    capacity, num_envs, n_step, gamma = 16, 2, 3, 0.9
    replay, state, history = fill(
        capacity, num_envs, steps, n_step=n_step, gamma=gamma, p_end=p_end, seed=seed, prioritized=prioritized
    )
    expected = {
        (t, e) for t in range(steps) for e in range(num_envs) if reference(history, capacity, n_step, gamma, t, e)[0]
    }
    if not expected:
        return
    if prioritized:
        state = replay.sync(state)
    batch = sample_256(replay, state, jax.random.key(seed))
    for b in np.flatnonzero(np.asarray(batch.weight) > 0):
        t, env = int(batch.obs_tm1[b, 0]), int(batch.obs_tm1[b, 1])
        valid, ret, disc, boot = reference(history, capacity, n_step, gamma, t, env)
        assert valid and float(batch.r_t[b]) == pytest.approx(ret, abs=1e-5)
        assert float(batch.discount_t[b]) == pytest.approx(disc, abs=1e-6)
        assert disc == 0 or int(batch.obs_t[b, 0]) == boot


_SAMPLERS: dict = {}


def sample_256(replay, state, key):
    """256 draws through one jitted program per kind of replay, reused by every example (their
    replays differ in the rows they hold, not in their configuration)."""
    if replay.prioritized not in _SAMPLERS:
        _SAMPLERS[replay.prioritized] = jax.jit(replay.sample, static_argnums=2)
    return _SAMPLERS[replay.prioritized](state, key, 256)


def test_an_unknown_sampler_is_refused_naming_the_registered_ones():
    with pytest.raises(ValueError, match=r"mode='newest' is unknown: choose one of \['latest', 'prioritized', 'uni"):
        make_replay(capacity=8, num_envs=1, mode="newest")
    refused = r"mode='uniform' is invalid: it does not read priorities, so it cannot be combined with prioritized=True"
    with pytest.raises(ValueError, match=refused):
        make_replay(capacity=8, num_envs=1, mode="uniform", prioritized=True)


def test_a_registered_sampler_is_what_sample_runs(monkeypatch):
    from jaxdqn.replay import samplers

    def newest_row(spec, state, key, batch_size, beta, gamma):  # every draw: env 0's row before the newest
        rows = jnp.full((batch_size,), ((state.count - 2) % spec.capacity) * spec.num_envs, jnp.int32)
        return samplers.transitions(spec, state, rows, jnp.ones(batch_size), 0.0, gamma)

    monkeypatch.setitem(samplers.SAMPLERS, "newest", samplers.Sampler(newest_row))
    replay = make_replay(capacity=8, num_envs=1, mode="newest")
    assert replay.spec.sampler == "newest" and not replay.prioritized and replay.sync is None
    state = replay.init(jnp.zeros(1))
    for t in range(5):
        state = replay.add(
            state,
            jnp.full((1, 1), float(t)),
            jnp.zeros(1, jnp.int32),
            jnp.ones(1),
            jnp.zeros(1, bool),
            jnp.zeros(1, bool),
            jnp.zeros(1, bool),
        )
    batch = replay.sample(state, jax.random.key(0), 3)
    np.testing.assert_array_equal(batch.obs_tm1[:, 0], [3.0, 3.0, 3.0])
    np.testing.assert_array_equal(batch.obs_t[:, 0], [4.0, 4.0, 4.0])
