"""Prioritised replay: priorities follow validity, refreshes, importance weights, NaN guards."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_replay import fill

from jaxdqn.host.loop import NonFiniteError, check_td_errors
from jaxdqn.replay import sum_tree


def leaves(state):
    return np.asarray(sum_tree.get(state.priorities, jnp.arange(state.priorities.capacity)))


@pytest.mark.parametrize("sync_every", [1, 3])
def test_synced_priorities_are_positive_exactly_on_valid_rows(sync_every):
    def sync_now(replay, state, t):
        return replay.sync(state, whole=False) if t % sync_every == 0 else state

    replay, state, _ = fill(
        capacity=9, num_envs=3, steps=40, n_step=2, prioritized=True, sync_every=sync_every, after_add=sync_now, seed=7
    )
    state = replay.sync(state)
    valid = np.asarray(replay.valid_mask(state)).reshape(-1)
    assert valid.sum() > 0 and (leaves(state) > 0).tolist() == valid.tolist()
    np.testing.assert_array_equal(leaves(state)[valid], 1.0)  # all entered at the initial max


def test_windowed_and_whole_syncs_agree():
    def windowed(replay, state, t):
        return replay.sync(state, whole=False)

    kwargs = dict(capacity=11, num_envs=2, steps=37, n_step=3, prioritized=True, seed=3)
    replay, every_step, _ = fill(**kwargs, after_add=windowed)
    replay, once, _ = fill(**kwargs)
    assert not bool(replay.sync_fits(once))
    np.testing.assert_array_equal(leaves(replay.sync(once, whole=True)), leaves(every_step))
    np.testing.assert_array_equal(leaves(replay.sync(once)), leaves(every_step))  # lax.cond picks the path


def test_update_priorities_writes_only_finite_errors_of_valid_rows():
    replay, state, _ = fill(capacity=8, num_envs=1, steps=6, p_end=0.0, prioritized=True, alpha=0.5, priority_eps=0.01)
    state = replay.sync(state)
    assert leaves(state)[:6].tolist() == [1, 1, 1, 1, 1, 0]  # row 5 is the newest
    index = jnp.array([0, 1, 2, 3, 5, 7])
    td = jnp.array([3.0, -0.5, jnp.nan, jnp.inf, 2.0, 4.0])
    state = replay.update_priorities(state, index, td)
    expected = [(3 + 0.01) ** 0.5, (0.5 + 0.01) ** 0.5, 1, 1, 1, 0, 0, 0]  # NaN/Inf and invalid rows untouched
    np.testing.assert_allclose(leaves(state), expected, rtol=1e-6)
    assert float(state.max_priority) == pytest.approx(3.01**0.5)


def test_update_priorities_reads_validity_as_of_the_last_sync():
    replay, state, _ = fill(capacity=8, num_envs=1, steps=4, p_end=0.0, prioritized=True, alpha=0.5, priority_eps=0.01)
    state = replay.sync(state)  # rows 0-2 valid, row 3 the newest
    no = np.zeros(1, bool)
    for t in range(2):  # rows 3 and 4 become valid, unsynced
        state = replay.add(state, np.full((1, 2), 4 + t, np.float32), np.zeros(1), np.ones(1), no, no, no)
    state = replay.update_priorities(state, jnp.array([2, 3, 4]), jnp.array([3.0, 8.0, 8.0]))
    assert leaves(state)[:6].tolist() == pytest.approx([1, 1, 3.01**0.5, 0, 0, 0])  # rows 3-4: leaf 0 at the sync
    assert float(state.max_priority) == pytest.approx(3.01**0.5)
    state = replay.sync(state)  # the rows added since enter at the running max
    assert leaves(state)[:6].tolist() == pytest.approx([1, 1, 3.01**0.5, 3.01**0.5, 3.01**0.5, 0])


def test_importance_weights_against_hand_computed_values():
    replay, state, _ = fill(capacity=8, num_envs=1, steps=5, p_end=0.0, prioritized=True, alpha=1.0, priority_eps=1e-9)
    state = replay.sync(state)  # rows 0..3 valid
    state = replay.update_priorities(state, jnp.arange(4), jnp.array([1.0, 2.0, 3.0, 4.0]))
    batch = replay.sample(state, jax.random.key(0), 64, 0.5)
    p = np.array([1.0, 2.0, 3.0, 4.0])
    prob = p / p.sum()
    raw = (4 * prob) ** -0.5  # (N P(i))**-beta over N = 4 valid rows
    index = np.asarray(batch.index)
    in_batch = np.unique(index)
    np.testing.assert_allclose(np.asarray(batch.weight), raw[index] / raw[in_batch].max(), rtol=1e-5)
    counts = np.bincount(index, minlength=4)
    np.testing.assert_allclose(counts / 64, prob, atol=1.5 / 64)  # stratified: within one draw per row


def test_nonfinite_td_errors_stop_the_run_with_step_and_seed():
    check_td_errors(np.array([0, 0]), 100)
    with pytest.raises(NonFiniteError, match=r"3 non-finite TD errors .* env step 500 in seed 1"):
        check_td_errors(np.array([0, 3, 1]), 500)
