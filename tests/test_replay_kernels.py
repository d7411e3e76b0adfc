"""The replay's CPU kernels against the jnp programs they replace (``make_replay(kernels=False)``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_replay import fill

from jaxdqn.replay import make_replay, sum_tree


def both(**kwargs):
    """The same filled buffer and its replay with and without the kernels."""
    replay, state, _ = fill(**kwargs)
    without = make_replay(
        capacity=kwargs["capacity"],
        num_envs=kwargs["num_envs"],
        n_step=kwargs.get("n_step", 1),
        gamma=kwargs.get("gamma", 0.9),
        prioritized=kwargs.get("prioritized", False),
        kernels=False,
    )
    if replay.prioritized:
        state = replay.sync(state)
    return replay, without, state


def assert_same_batches(ours, reference):
    for name in ("obs_tm1", "a_tm1", "obs_t", "index"):
        np.testing.assert_array_equal(np.asarray(getattr(ours, name)), np.asarray(getattr(reference, name)), name)
    for name in ("r_t", "discount_t", "weight"):
        np.testing.assert_allclose(np.asarray(getattr(ours, name)), np.asarray(getattr(reference, name)), rtol=1e-6)


@pytest.mark.parametrize("prioritized", [False, True])
@pytest.mark.parametrize("n_step", [1, 3])
def test_sampled_transitions_equal_the_jnp_program(prioritized, n_step):
    # 70 steps into 16 rows: the ring has wrapped, windows cut at ends, resets and the cursor
    replay, without, state = both(capacity=16, num_envs=3, steps=70, n_step=n_step, prioritized=prioritized, p_end=0.2)
    sample = jax.jit(lambda s, k: replay.sample(s, k, 512, 0.4))
    kernel = "jaxdqn_replay_prioritized_sample" if prioritized else "jaxdqn_replay_transitions"
    assert kernel in sample.lower(state, jax.random.key(0)).as_text()  # prioritised: the draw and the windows in one
    for seed in range(3):
        key = jax.random.key(seed)
        assert_same_batches(sample(state, key), without.sample(state, key, 512, 0.4))


def test_observations_of_any_dtype_and_shape_are_copied_whole():
    replay, without = (make_replay(capacity=6, num_envs=2, n_step=2, kernels=k) for k in (True, False))
    state = replay.init(np.zeros((3, 2), np.uint8))
    for t in range(9):
        obs = np.full((2, 3, 2), t, np.uint8) + np.arange(6, dtype=np.uint8).reshape(1, 3, 2) * 20
        state = replay.add(state, obs, np.ones(2), np.ones(2), np.zeros(2, bool), np.zeros(2, bool), np.zeros(2, bool))
    ours, reference = replay.sample(state, jax.random.key(3), 64), without.sample(state, jax.random.key(3), 64)
    assert ours.obs_tm1.dtype == jnp.uint8 and ours.obs_tm1.shape == (64, 3, 2)
    assert_same_batches(ours, reference)


def test_vmapped_buffers_sample_as_each_does_alone():
    replay, without, state = both(capacity=12, num_envs=2, steps=30, n_step=2, prioritized=True, seed=1)
    other = both(capacity=12, num_envs=2, steps=30, n_step=2, prioritized=True, seed=2)[2]
    states = jax.tree.map(lambda *leaves: jnp.stack(leaves), state, other)
    keys = jax.random.split(jax.random.key(5), 2)
    batches = jax.jit(jax.vmap(lambda s, k: replay.sample(s, k, 128, 0.6)))(states, keys)
    for member, alone in enumerate((state, other)):
        assert_same_batches(
            jax.tree.map(lambda x, m=member: x[m], batches), without.sample(alone, keys[member], 128, 0.6)
        )


@pytest.mark.parametrize("frame_stack", [1, 3])
def test_priority_refresh_equals_the_jnp_program(frame_stack):
    kwargs = dict(capacity=10, num_envs=2, n_step=2, prioritized=True, alpha=0.7, priority_eps=0.01)
    replay, without = (make_replay(**kwargs, frame_stack=frame_stack, kernels=k) for k in (True, False))
    state = replay.init(np.zeros((2, frame_stack), np.float32))
    rng = np.random.default_rng(0)
    reset = np.zeros(2, bool)
    for t in range(23):  # wrapped: with frame stacking the oldest rows are not sampleable
        terminated = np.array([t % 7 == 6, t % 5 == 4]) & ~reset
        obs = np.full((2, 2, frame_stack), t, np.float32)
        state = replay.add(state, obs, np.zeros(2), np.ones(2), terminated, np.zeros(2, bool), reset)
        reset = terminated
    state = jax.tree.map(jnp.copy, replay.sync(state))  # count and synced: one buffer each, to donate
    index = jnp.asarray(np.r_[rng.integers(0, 20, 14), 7, 7, -1, 25, 3, 4], jnp.int32)  # duplicates, out of range
    td = jnp.asarray(np.r_[rng.normal(size=14), 2.0, -3.0, 1.0, 1.0, np.nan, np.inf], jnp.float32)
    update = jax.jit(replay.update_priorities, donate_argnums=0)
    assert "jaxdqn_replay_refresh_priorities" in update.lower(state, index, td).as_text()
    reference = without.update_priorities(state, index, td)
    before = np.asarray(sum_tree.get(state.priorities, jnp.arange(20)))
    pointer = state.priorities.nodes.unsafe_buffer_pointer()
    ours = update(state, index, td)
    assert ours.priorities.nodes.unsafe_buffer_pointer() == pointer  # updated where it lay
    leaves = jnp.arange(20)
    refreshed = np.asarray(sum_tree.get(ours.priorities, leaves))
    np.testing.assert_allclose(refreshed, np.asarray(sum_tree.get(reference.priorities, leaves)), rtol=1e-6)
    assert (refreshed != before).sum() >= 5  # entries landed (not only skipped ones)
    np.testing.assert_allclose(float(ours.max_priority), float(reference.max_priority), rtol=1e-6)
    np.testing.assert_allclose(float(sum_tree.total(ours.priorities)), refreshed.astype(np.float64).sum(), rtol=1e-6)


def test_kernel_wrappers_name_the_misfit_argument():
    from jaxdqn.kernels.replay import n_step_transitions, prioritized_transitions, refresh_priorities, sync_priorities

    obs, info, cursor = jnp.zeros((4, 2, 3)), jnp.zeros((4, 2, 3)), jnp.zeros(3, jnp.int32)
    rows, priority = jnp.zeros(5, jnp.int32), jnp.ones(5)
    with pytest.raises(ValueError, match=r"info of shape \(4, 2, 3\) and dtype int32 is not a ring's records"):
        n_step_transitions(obs, info.astype(jnp.int32), 0, rows, priority, 1.0, 0.9, 1)
    with pytest.raises(ValueError, match=r"info of shape \(4, 2\) and dtype float32 is not a ring's records"):
        n_step_transitions(obs, info[..., 0], 0, rows, priority, 1.0, 0.9, 1)
    with pytest.raises(ValueError, match=r"obs of shape \(3, 2, 3\) does not fit a ring of info \(4, 2, 3\)"):
        n_step_transitions(obs[:3], info, 0, rows, priority, 1.0, 0.9, 1)
    with pytest.raises(ValueError, match=r"rows of shape \(5,\) and priority of shape \(4,\)"):
        n_step_transitions(obs, info, 0, rows, priority[:4], 1.0, 0.9, 1)
    with pytest.raises(ValueError, match=r"cursor of shape \(\) and dtype int32: need \[W\] int32, the count first"):
        n_step_transitions(obs, info, jnp.int32(0), rows, priority, 1.0, 0.9, 1)
    with pytest.raises(ValueError, match=r"index of shape \(5,\) and td of shape \(4,\) must be the same one axis"):
        refresh_priorities(sum_tree.init(16), cursor, rows, priority[:4], 0.6, 1e-6)
    with pytest.raises(ValueError, match=r"nodes of shape \(17,\) do not fit a tree over capacity=8"):
        refresh_priorities(sum_tree.SumTree(jnp.zeros(17), 8), cursor, rows, priority, 0.6, 1e-6)
    with pytest.raises(ValueError, match=r"cursor of shape \(2,\) and dtype int32: need \[3\] int32 \(count, synced"):
        refresh_priorities(sum_tree.init(8), cursor[:2], rows, priority, 0.6, 1e-6)
    with pytest.raises(ValueError, match=r"index of shape \(5, 1\) must have one axis"):
        sync_priorities(sum_tree.init(8), info, cursor, rows[:, None], 0)
    with pytest.raises(ValueError, match=r"a tree over 16 rows does not fit a ring of info \(4, 2, 3\)"):
        sync_priorities(sum_tree.init(16), info, cursor, rows, 0)
    key = jax.random.key_data(jax.random.key(0))
    with pytest.raises(ValueError, match=r"a tree over 16 rows does not fit a ring of info \(4, 2, 3\)"):
        prioritized_transitions(obs, info, 0, sum_tree.init(16), key, 1.0, 0.9, 1, 5)
    with pytest.raises(ValueError, match=r"info of shape \(4, 2, 2\) and dtype float32 is not a ring's records"):
        prioritized_transitions(obs, info[..., :2], 0, sum_tree.init(8), key, 1.0, 0.9, 1, 5)


def test_keys_vmapped_over_one_shared_buffer_read_it_in_place():
    replay, without, state = both(capacity=40, num_envs=3, steps=90, n_step=3, prioritized=True, seed=4)
    keys = jax.random.split(jax.random.key(8), 5)
    program = jax.jit(jax.vmap(lambda s, k: replay.sample(s, k, 64, 0.5), in_axes=(None, 0)))
    compiled = program.lower(state, keys).compile().as_text()
    assert "f32[5,40,3," not in compiled and "f32[5,144]" not in compiled  # no per-key copy of obs or the tree
    batches = program(state, keys)
    for g in range(5):
        assert_same_batches(jax.tree.map(lambda x, g=g: x[g], batches), without.sample(state, keys[g], 64, 0.5))


@pytest.mark.parametrize("frame_stack", [1, 3])
def test_windowed_sync_equals_the_jnp_program(frame_stack):
    kwargs = dict(capacity=10, num_envs=2, n_step=2, prioritized=True, sync_every=2)
    replay, without = (make_replay(**kwargs, frame_stack=frame_stack, kernels=k) for k in (True, False))
    sync = jax.jit(lambda s: replay.sync(s, whole=False), donate_argnums=0)
    reference = replay.init(np.zeros((2, frame_stack), np.float32))
    assert "jaxdqn_replay_sync_priorities" in sync.lower(reference).as_text()
    state, reset = jax.tree.map(jnp.copy, reference), np.zeros(2, bool)  # buffers of its own, to donate
    for t in range(27):  # wraps the ring; episodes end and restart
        terminated = np.array([t % 6 == 5, t % 4 == 3]) & ~reset
        row = (np.full((2, 2, frame_stack), t, np.float32), np.zeros(2), np.ones(2), terminated, np.zeros(2, bool))
        state, reference = replay.add(state, *row, reset), without.add(reference, *row, reset)
        reset = terminated
        if t % 2 == 1:
            state, reference = sync(state), without.sync(reference, whole=False)
            np.testing.assert_array_equal(
                np.asarray(sum_tree.get(state.priorities, jnp.arange(20))),
                np.asarray(sum_tree.get(reference.priorities, jnp.arange(20))),
            )
    assert (np.asarray(sum_tree.get(state.priorities, jnp.arange(20))) == 0).sum() >= 2  # invalid rows got 0
