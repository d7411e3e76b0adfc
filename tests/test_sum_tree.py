"""Sum-tree oracles: exact probabilities, a sequential numpy reference, float64 totals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from jaxdqn.replay import sum_tree


def tree_with(capacity, leaves, branching=sum_tree.BRANCHING):
    tree = sum_tree.init(capacity, branching)
    return sum_tree.set(tree, jnp.arange(len(leaves)), jnp.asarray(leaves, jnp.float32))


def check_parents(tree):
    """Every stored parent equals the float32 sum of its children (no drift, nothing stale)."""
    nodes = np.asarray(tree.nodes)
    for (child_offset, child_size), (offset, size) in zip(tree.levels[:-1], tree.levels[1:]):
        children = nodes[child_offset : child_offset + child_size].reshape(-1, tree.branching)
        np.testing.assert_allclose(
            nodes[offset : offset + len(children)], children.sum(axis=1, dtype=np.float32), rtol=1e-6
        )
        assert not nodes[offset + len(children) : offset + size].any()  # padding parents stay 0


@pytest.mark.parametrize("capacity", [1, 3, 1000, 2**20])
def test_layout_and_totals_for_any_capacity(capacity):
    rng = np.random.default_rng(capacity)
    count = min(capacity, 5000)
    leaves = rng.uniform(0.1, 2.0, count).astype(np.float32)
    tree = tree_with(capacity, leaves)
    offset, size = tree.levels[-1]
    assert size == sum_tree.BRANCHING and tree.nodes.shape == (offset + size,)
    np.testing.assert_allclose(float(sum_tree.total(tree)), leaves.astype(np.float64).sum(), rtol=1e-6)
    check_parents(tree)
    drawn = np.asarray(sum_tree.sample(tree, jax.random.key(0), 4096))
    assert drawn.min() >= 0 and drawn.max() < count


def test_capacity_one_always_returns_its_item():
    tree = tree_with(1, [0.3])
    assert set(np.asarray(sum_tree.sample(tree, jax.random.key(1), 64)).tolist()) == {0}


@pytest.mark.parametrize("branching", [2, 16])
def test_sampling_frequencies_match_exact_probabilities(branching):
    capacity = 1000
    rng = np.random.default_rng(0)
    leaves = np.zeros(capacity, np.float32)
    live = rng.choice(capacity - 10, 40, replace=False)  # the last 10 leaves are never filled
    leaves[live] = rng.uniform(0.2, 3.0, 40)
    tree = sum_tree.set(sum_tree.init(capacity, branching), jnp.arange(capacity - 10), jnp.asarray(leaves[:-10]))
    keys = jax.random.split(jax.random.key(42), 1000)
    draws = np.asarray(jax.jit(jax.vmap(lambda k: sum_tree.sample(tree, k, 1000)))(keys)).ravel()
    assert draws.size == 1_000_000
    counts = np.bincount(draws, minlength=capacity)
    expected = leaves.astype(np.float64) / leaves.sum() * draws.size
    assert counts[leaves == 0].sum() == 0  # zero-priority and unfilled leaves are never drawn
    np.testing.assert_allclose(counts[live], expected[live], rtol=0.01)
    chi2 = ((counts[live] - expected[live]) ** 2 / expected[live]).sum()
    assert chi2 < stats.chi2.ppf(0.999, df=len(live) - 1)


FINDS = [sum_tree.find, sum_tree.find_jnp]  # on CPU: the kernel, and the portable jnp descent
SETS = [sum_tree.set, sum_tree.set_jnp]


@pytest.mark.parametrize("find", FINDS)
def test_zero_leaves_are_never_found_even_at_the_top_of_the_range(find):
    leaves = np.array([0, 2, 0, 0, 1, 0, 3, 0, 0, 0], np.float32)
    for branching in (2, 3, 16):
        tree = tree_with(10, leaves, branching)
        total = float(sum_tree.total(tree))
        targets = jnp.array(
            [0.0, 1.999, 2.0, 2.5, 3.0, 5.999, total, np.nextafter(total, np.inf), total * 2], jnp.float32
        )
        found = np.asarray(find(tree, targets)).tolist()
        assert found == [1, 1, 4, 4, 6, 6, 6, 6, 6]


def test_empty_leading_leaves_are_skipped():
    tree = tree_with(40, np.r_[np.zeros(37), [1.0, 0.0, 1.0]])
    found = np.asarray(sum_tree.sample(tree, jax.random.key(3), 512))
    assert set(found.tolist()) == {37, 39}


@pytest.mark.parametrize("set_leaves", SETS)
def test_batched_set_equals_sequential_writes_with_last_occurrence_winning(set_leaves):
    rng = np.random.default_rng(1)
    capacity = 300
    tree = tree_with(capacity, rng.uniform(size=capacity))
    reference = np.asarray(sum_tree.get(tree, jnp.arange(capacity)), np.float64)
    set_jit = jax.jit(set_leaves)
    for _ in range(20):
        indices = rng.integers(0, 20, 64)  # many duplicates
        values = rng.uniform(size=64).astype(np.float32)
        tree = set_jit(tree, indices, values)
        for i, v in zip(indices, values):
            reference[i] = v
    np.testing.assert_array_equal(np.asarray(sum_tree.get(tree, jnp.arange(capacity))), reference.astype(np.float32))
    check_parents(tree)
    np.testing.assert_allclose(float(sum_tree.total(tree)), reference.sum(), rtol=1e-6)


@pytest.mark.parametrize("set_leaves", SETS)
def test_no_root_drift_after_a_million_random_updates(set_leaves):
    capacity, batch, rounds = 4096, 1000, 1000
    rng = np.random.default_rng(2)
    indices = rng.integers(0, capacity, (rounds, batch)).astype(np.int32)
    values = (rng.uniform(size=(rounds, batch)) ** 3 * 10).astype(np.float32)  # a wide spread

    @jax.jit
    def run(tree, indices, values):
        return jax.lax.fori_loop(0, rounds, lambda r, t: set_leaves(t, indices[r], values[r]), tree)

    tree = run(sum_tree.init(capacity), indices, values)
    leaves = np.zeros(capacity)
    for r in range(rounds):
        leaves[indices[r]] = values[r]  # numpy's fancy assignment: the last occurrence wins
    total = float(sum_tree.total(tree))
    assert abs(total - leaves.sum()) / leaves.sum() <= 1e-6
    np.testing.assert_array_equal(np.asarray(sum_tree.get(tree, jnp.arange(capacity))), leaves.astype(np.float32))


def test_rebuild_matches_set():
    rng = np.random.default_rng(4)
    leaves = rng.uniform(size=777).astype(np.float32)
    built = sum_tree.rebuild(sum_tree.init(777), leaves)
    np.testing.assert_allclose(np.asarray(built.nodes), np.asarray(tree_with(777, leaves).nodes), rtol=1e-6)


def test_vmapped_trees_stay_independent():
    trees = jax.vmap(lambda _: sum_tree.init(50))(jnp.arange(3))
    indices = jnp.array([[0, 1], [10, 11], [20, 21]])
    values = jnp.array([[1.0, 2.0], [3.0, 4.0], [5.0, 0.0]])
    trees = jax.vmap(sum_tree.set)(trees, indices, values)
    np.testing.assert_allclose(np.asarray(jax.vmap(sum_tree.total)(trees)), [3.0, 7.0, 5.0])
    drawn = np.asarray(jax.vmap(lambda t, k: sum_tree.sample(t, k, 100))(trees, jax.random.split(jax.random.key(0), 3)))
    assert set(drawn[0]) <= {0, 1} and set(drawn[1]) <= {10, 11} and set(drawn[2]) == {20}


@pytest.mark.parametrize("capacity, branching", [(0, 16), (-3, 16), (2.5, 16), (10, 1), (True, 16)])
def test_init_rejects_bad_arguments(capacity, branching):
    name = "capacity" if capacity in (0, -3, 2.5) or capacity is True else "branching"
    with pytest.raises(ValueError, match=rf"{name}=.* must be an integer"):
        sum_tree.init(capacity, branching)


@pytest.mark.parametrize("set_leaves", SETS)
def test_out_of_range_indices_skip_their_entries(set_leaves):
    tree = tree_with(20, np.ones(20))
    tree = set_leaves(tree, jnp.array([-1, 3, 20, 3, 10**6]), jnp.array([9.0, 2.0, 9.0, 5.0, 9.0]))
    expected = np.ones(20)
    expected[3] = 5.0
    np.testing.assert_array_equal(np.asarray(sum_tree.get(tree, jnp.arange(20))), expected)
    assert float(sum_tree.total(tree)) == expected.sum()
    check_parents(tree)


@pytest.mark.parametrize("capacity, branching", [(1, 16), (3, 2), (1000, 16), (2**20, 16), (777, 5)])
def test_cpu_kernels_agree_with_the_jnp_versions(capacity, branching):
    rng = np.random.default_rng(capacity)
    tree = sum_tree.init(capacity, branching)
    indices = rng.integers(-2, capacity + 2, 3000).astype(np.int32)  # duplicates and skipped entries
    values = (rng.uniform(size=3000) * (rng.uniform(size=3000) > 0.3)).astype(np.float32)  # zeros too
    by_kernel, by_jnp = sum_tree.set(tree, indices, values), sum_tree.set_jnp(tree, indices, values)
    leaf_count = tree.levels[0][1]
    np.testing.assert_array_equal(np.asarray(by_kernel.nodes[:leaf_count]), np.asarray(by_jnp.nodes[:leaf_count]))
    np.testing.assert_allclose(np.asarray(by_kernel.nodes), np.asarray(by_jnp.nodes), rtol=1e-6)
    total = float(sum_tree.total(by_kernel))
    if total == 0:
        return
    targets = jnp.asarray(np.r_[rng.uniform(0, total, 4096), 0.0, total, total * 1.5], jnp.float32)
    items, priorities = sum_tree.find_with_priorities(by_kernel, targets)
    np.testing.assert_array_equal(np.asarray(items), np.asarray(sum_tree.find_jnp(by_kernel, targets)))
    np.testing.assert_array_equal(np.asarray(priorities), np.asarray(sum_tree.get(by_kernel, items)))
    assert (np.asarray(priorities) > 0).all()


def strata(tree, key, batch_size):
    """The stratified targets ``(k + u_k) * total / batch_size`` of ``jax.random.uniform``'s ``u``."""
    u = jax.random.uniform(key, (batch_size,))
    return (jnp.arange(batch_size) + u) * (sum_tree.total(tree) / batch_size)


@pytest.mark.parametrize("capacity", [1, 3, 1000, 2**20])
def test_sample_kernel_draws_the_uniforms_of_jax_random(capacity):
    rng = np.random.default_rng(capacity)
    count = min(capacity, 5000)
    tree = tree_with(capacity, rng.uniform(0.1, 2.0, count) * (rng.uniform(size=count) < 0.7) + (count == 1))
    sample = jax.jit(lambda t, k: sum_tree.sample_with_priorities(t, k, 256))
    assert "jaxdqn_sum_tree_sample" in sample.lower(tree, jax.random.key(0)).as_text()
    for seed in range(3):
        items, priorities = sample(tree, jax.random.key(seed))
        expected = sum_tree.find_jnp(tree, strata(tree, jax.random.key(seed), 256))
        np.testing.assert_array_equal(np.asarray(items), np.asarray(expected))
        np.testing.assert_array_equal(np.asarray(priorities), np.asarray(sum_tree.get(tree, expected)))


def test_sample_takes_any_key():
    tree = tree_with(50, np.arange(50.0) % 3)
    raw = sum_tree.sample(tree, jax.random.PRNGKey(4), 64)  # a raw uint32 key: the default implementation
    np.testing.assert_array_equal(np.asarray(raw), np.asarray(sum_tree.sample(tree, jax.random.key(4), 64)))
    for key in (jax.random.key(4, impl="rbg"), jax.random.key(4, impl="unsafe_rbg")):
        program = jax.jit(lambda t, k: sum_tree.sample(t, k, 64)).lower(tree, key).as_text()
        assert "jaxdqn_sum_tree_sample" not in program  # the kernel draws threefry uniforms only
        np.testing.assert_array_equal(
            np.asarray(sum_tree.sample(tree, key, 64)), sum_tree.find_jnp(tree, strata(tree, key, 64))
        )
    with jax.threefry_partitionable(False):
        key = jax.random.key(4)
        np.testing.assert_array_equal(
            np.asarray(sum_tree.sample(tree, key, 64)), sum_tree.find_jnp(tree, strata(tree, key, 64))
        )


def test_kernels_run_on_cpu_under_vmap_and_update_in_place():
    trees = jax.vmap(lambda _: sum_tree.init(100))(jnp.arange(4))
    indices = jnp.arange(8).reshape(4, 2) * 10
    values = jnp.arange(1.0, 9.0).reshape(4, 2)
    set_jit = jax.jit(jax.vmap(sum_tree.set), donate_argnums=0)
    assert "jaxdqn_sum_tree_set" in set_jit.lower(trees, indices, values).as_text()
    pointer = trees.nodes.unsafe_buffer_pointer()
    trees = set_jit(trees, indices, values)
    assert trees.nodes.unsafe_buffer_pointer() == pointer  # the tree was updated where it lay
    np.testing.assert_array_equal(np.asarray(jax.vmap(sum_tree.total)(trees)), [3.0, 7.0, 11.0, 15.0])
    targets = jnp.array([0.5, 5.0])  # the same targets for every tree (5.0 >= tree 0's total)
    find_jit = jax.jit(jax.vmap(sum_tree.find, in_axes=(0, None)))
    assert "jaxdqn_sum_tree_find" in find_jit.lower(trees, targets).as_text()
    np.testing.assert_array_equal(np.asarray(find_jit(trees, targets)), [[0, 10], [20, 30], [40, 50], [60, 60]])
    tree = jax.tree.map(lambda x: x[1], trees)  # one tree, the targets batched: read in place, not copied
    shared_jit = jax.jit(jax.vmap(sum_tree.find, in_axes=(None, 0)))
    batched_targets = jnp.array([[0.5, 5.0], [2.9, 3.1], [6.9, 7.5]])
    assert "f32[3,128]" not in shared_jit.lower(tree, batched_targets).compile().as_text()
    np.testing.assert_array_equal(np.asarray(shared_jit(tree, batched_targets)), [[20, 30], [20, 30], [30, 30]])


def test_kernels_accept_trees_sharded_over_devices():
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:2]), ("members",))
    sharded = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("members"))
    trees = jax.device_put(jax.vmap(lambda _: sum_tree.init(100))(jnp.arange(4)), sharded)
    indices = jax.device_put(jnp.arange(8).reshape(4, 2) * 10, sharded)
    values = jax.device_put(jnp.arange(1.0, 9.0).reshape(4, 2), sharded)
    trees = jax.jit(jax.vmap(sum_tree.set))(trees, indices, values)
    np.testing.assert_array_equal(np.asarray(jax.vmap(sum_tree.total)(trees)), [3.0, 7.0, 11.0, 15.0])


def test_kernels_take_empty_batches():
    tree = tree_with(10, np.arange(10.0))
    unchanged = sum_tree.set(tree, jnp.zeros(0, jnp.int32), jnp.zeros(0))
    np.testing.assert_array_equal(np.asarray(unchanged.nodes), np.asarray(tree.nodes))
    assert sum_tree.find(tree, jnp.zeros(0)).shape == (0,)


def test_kernel_wrappers_reject_nodes_of_the_wrong_length():
    from jaxdqn.kernels.sum_tree import set_leaves

    with pytest.raises(ValueError, match=r"nodes of shape \(4, 112\) do not fit .*capacity=100.*need \[\.\.\., 128\]"):
        set_leaves(jnp.zeros((4, 112)), jnp.zeros((4, 2), jnp.int32), jnp.zeros((4, 2)), 100, 16)


PRIORITIES = st.one_of(st.just(0.0), st.floats(2.0**-20, 5.0, width=32))
SET_BOTH = jax.jit(lambda tree, i, v: (sum_tree.set(tree, i, v), sum_tree.set_jnp(tree, i, v)))
FIND_BOTH = jax.jit(lambda tree, t: (sum_tree.find(tree, t), sum_tree.find_jnp(tree, t)))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    # priorities are 0 or normal floats (the replay's are >= priority_eps ** alpha): XLA:CPU
    # flushes subnormals to zero, so a parent of a 1e-45 leaf would read 0 in either path
    writes=st.lists(st.tuples(st.integers(-3, 302), PRIORITIES), min_size=24, max_size=24),
    fill=PRIORITIES,
    fractions=st.lists(st.floats(0.0, 1.0, exclude_max=True), min_size=16, max_size=16),
)
def test_any_batch_of_writes_is_applied_in_order_and_found_as_the_inverse_cdf(writes, fill, fractions):
    """Duplicates (the last wins), skipped out-of-range indices and zero priorities, in the CPU
    kernel and in the jnp definition alike, against a sequential numpy reference."""
    capacity = 300
    start = np.full(capacity, fill, np.float32)
    tree = sum_tree.rebuild(sum_tree.init(capacity), start)
    indices = np.array([i for i, _ in writes], np.int32)
    values = np.array([v for _, v in writes], np.float32)
    expected = start.copy()
    for index, value in zip(indices, values):
        if 0 <= index < capacity:
            expected[index] = value
    for updated in SET_BOTH(tree, indices, values):
        np.testing.assert_array_equal(np.asarray(updated.nodes[:capacity]), expected)
        check_parents(updated)
    kernel_tree = SET_BOTH(tree, indices, values)[0]
    if expected.sum() <= 0:
        return
    targets = np.asarray(fractions, np.float32) * np.float32(sum_tree.total(kernel_tree))
    found, found_jnp = (np.asarray(items) for items in FIND_BOTH(kernel_tree, targets))
    np.testing.assert_array_equal(found, found_jnp)
    assert (expected[found] > 0).all()  # a zero-priority leaf is never found
    below = np.concatenate([[0.0], np.cumsum(expected, dtype=np.float64)])
    assert np.all(below[found] <= targets * (1 + 1e-5) + 1e-6) and np.all(
        targets <= below[found + 1] * (1 + 1e-5) + 1e-6
    )
