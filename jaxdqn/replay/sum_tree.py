"""A flat-array sum tree for prioritised sampling: pure functions over a ``SumTree`` pytree.

Layout: a ``branching``-ary tree (default 16) stored level by level in one flat float32 array,
leaves first (the capacity rounded up to a multiple of ``branching``; padding leaves stay 0),
then each parent level, up to a top level of ``branching`` nodes whose sum is the total. A wide
node makes the tree shallow (2**20 leaves: 5 levels instead of 20 binary ones), and on CPU and
accelerators the cost of ``set`` and ``sample`` is the number of dependent gathers and scatters,
not their width: each level is one ``[batch, branching]`` block of work.

``set`` recomputes every touched parent from its children (never ``parent += delta``), so the
total is a fresh float32 sum of the current leaves and does not drift however many updates run.
``sample`` descends with an inverse-CDF search that only steps into children of positive mass,
so a zero-priority or never-written leaf is never returned, not even for a draw at the very top
of the range where float rounding would otherwise run past the last child.

On CPU, ``set``, ``find`` and ``sample`` (its uniforms included) run as one kernel call each
(``jaxdqn.kernels.sum_tree``: the same descent and the same in-place update, compiled with
numba), because XLA:CPU pays a fixed latency per dependent kernel and the jnp versions chain one or two
per level; elsewhere (GPU, TPU) the jnp versions ``set_jnp`` and ``find_jnp`` run.
``jax.lax.platform_dependent`` picks at lowering time, so one traced program serves either, and
where the kernels cannot run (or ``JAXDQN_CPU_KERNELS=0``) the jnp versions run on CPU too
(``jaxdqn.kernels.dispatch``).

Shapes are for one tree; ``jax.vmap`` batches trees (e.g. one per seed) with no change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax.typing import ArrayLike

from jaxdqn.kernels import dispatch
from jaxdqn.kernels.layout import BRANCHING, level_layout


@struct.dataclass
class SumTree:
    """Priorities of ``capacity`` items and their partial sums, in one flat array.

    ``nodes[offset_0 + i]`` is the priority of item ``i``; see ``level_layout`` for the rest.
    """

    nodes: jax.Array  # [num_nodes] float32
    capacity: int = struct.field(pytree_node=False)
    branching: int = struct.field(pytree_node=False, default=BRANCHING)

    @property
    def levels(self) -> tuple[tuple[int, int], ...]:
        return level_layout(self.capacity, self.branching)


def level_rows(nodes, offset: int, size: int, branching: int) -> jax.Array:
    """Level at ``offset`` as ``[size / branching, branching]``: row ``n`` holds the children of
    node ``n`` of the level above (gathering whole rows is faster than single elements)."""
    return nodes[offset : offset + size].reshape(-1, branching)


def init(capacity: int, branching: int = BRANCHING) -> SumTree:
    """An all-zero tree over ``capacity >= 1`` items (``branching >= 2`` children per node)."""
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity={capacity!r} is invalid: must be an integer >= 1.")
    if isinstance(branching, bool) or not isinstance(branching, int) or branching < 2:
        raise ValueError(f"branching={branching!r} is invalid: must be an integer >= 2.")
    offset, size = level_layout(capacity, branching)[-1]
    return SumTree(nodes=jnp.zeros((offset + size,), jnp.float32), capacity=capacity, branching=branching)


def total(tree: SumTree) -> jax.Array:
    """``[]`` sum of all priorities: the top level's nodes added left to right, the order in
    which the CPU sampling kernels add them (so both paths draw against the same float32 total,
    and the kernels need no separate reduction: XLA:CPU runs one as a kernel of its own)."""
    offset, size = tree.levels[-1]
    top = tree.nodes[offset : offset + size]
    running = top[0]
    for child in range(1, size):
        running = running + top[child]
    return running


def get(tree: SumTree, indices: ArrayLike) -> jax.Array:
    """``[K]`` priorities of items ``indices [K]``."""
    return tree.nodes[jnp.asarray(indices, jnp.int32)]


def set(tree: SumTree, indices: ArrayLike, values: ArrayLike) -> SumTree:  # noqa: A001 - the sum-tree vocabulary
    """``set_jnp``'s update; on CPU one in-place kernel call whose recomputed parents may round
    differently from ``set_jnp``'s (float32 sums in another order)."""
    indices, values = jnp.asarray(indices, jnp.int32), jnp.asarray(values, jnp.float32)

    def on_cpu(nodes, indices, values):
        from jaxdqn.kernels.sum_tree import set_leaves

        return set_leaves(nodes, indices, values, tree.capacity, tree.branching)

    def portable(nodes, indices, values):
        return set_jnp(SumTree(nodes, tree.capacity, tree.branching), indices, values).nodes

    nodes = dispatch.kernel_or_definition(on_cpu, portable, tree.nodes, indices, values)
    return SumTree(nodes, tree.capacity, tree.branching)


def set_jnp(tree: SumTree, indices: ArrayLike, values: ArrayLike) -> SumTree:
    """Set ``priority[indices[k]] = values[k]`` for ``indices [K]`` int, ``values [K] >= 0``.

    Duplicate rule: when an index appears more than once, its last occurrence in ``indices``
    wins (as if the writes were applied in order). An index outside ``[0, capacity)`` skips its
    entry: callers mark the entries to leave alone that way instead of writing back the old
    value, because reading this tree's leaves in the same program makes XLA copy the whole
    tree instead of updating it in place.

    Cost ``O(K * branching * depth)``: the leaves being replaced serve as scratch space to find
    each index's last occurrence (a scatter-max of positions), then every touched parent of a
    level is recomputed from its gathered children, or, where the level below has no more
    nodes than the ``K * branching`` children a gather would read, the level is recomputed whole.
    """
    indices = jnp.asarray(indices, jnp.int32)
    values = jnp.asarray(values, jnp.float32)
    skipped = (indices < 0) | (indices >= tree.capacity)
    target = jnp.where(skipped, tree.nodes.shape[0], indices)  # out of bounds: the scatters drop it
    positions = jnp.arange(indices.shape[0], dtype=jnp.float32)
    scratch = tree.nodes.at[target].set(-1.0, mode="drop").at[target].max(positions, mode="drop")
    winner = jnp.clip(scratch[jnp.where(skipped, 0, indices)].astype(jnp.int32), 0, indices.shape[0] - 1)
    nodes = scratch.at[target].set(values[winner], mode="drop")  # duplicates all write the winner's value
    indices = jnp.where(skipped, 0, indices)  # recomputing leaf 0's parents is harmless
    levels, b = tree.levels, tree.branching
    node = indices
    for (child_offset, child_size), (offset, _) in zip(levels[:-1], levels[1:]):
        if child_size <= indices.shape[0] * b:  # no smaller than the gathered children
            sums = jnp.sum(level_rows(nodes, child_offset, child_size, b), axis=1)
            nodes = nodes.at[offset + jnp.arange(sums.shape[0])].set(sums)  # a scatter stays in place
            continue
        node = node // b
        sums = jnp.sum(level_rows(nodes, child_offset, child_size, b)[node], axis=1)
        nodes = nodes.at[offset + node].set(sums)  # duplicates write the same sum
    return SumTree(nodes=nodes, capacity=tree.capacity, branching=tree.branching)


def rebuild(tree: SumTree, leaves: ArrayLike) -> SumTree:
    """A tree holding ``leaves [capacity] >= 0``, every level summed whole: ``O(capacity)``
    work, cheaper than ``set`` when most leaves change."""
    (_, leaf_size), *_ = tree.levels
    padded = jnp.zeros((leaf_size,), jnp.float32).at[: tree.capacity].set(jnp.asarray(leaves, jnp.float32))
    parts = [padded]
    for _ in tree.levels[1:]:
        sums = jnp.sum(parts[-1].reshape(-1, tree.branching), axis=1)
        parts.append(jnp.pad(sums, (0, -sums.shape[0] % tree.branching)))
    return SumTree(nodes=jnp.concatenate(parts), capacity=tree.capacity, branching=tree.branching)


def find(tree: SumTree, targets: ArrayLike) -> jax.Array:
    """``[B]`` int32 items ``i`` with ``prefix(i) <= targets[b] < prefix(i) + priority(i)``: the
    inverse CDF of the priorities for ``targets [B]`` in ``[0, total)`` (see ``find_jnp``); on
    CPU one kernel call returning the same items."""
    return find_with_priorities(tree, targets)[0]


def find_with_priorities(tree: SumTree, targets: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """``find``'s items ``[B]`` int32 and their priorities ``[B]`` float32 (on CPU, from the
    same kernel call)."""
    targets = jnp.asarray(targets, jnp.float32)

    def on_cpu(nodes, targets):
        from jaxdqn.kernels.sum_tree import find_leaves

        return find_leaves(nodes, targets, tree.capacity, tree.branching)

    def portable(nodes, targets):
        items = find_jnp(SumTree(nodes, tree.capacity, tree.branching), targets)
        return items, nodes[items]

    return dispatch.kernel_or_definition(on_cpu, portable, tree.nodes, targets)


def find_jnp(tree: SumTree, targets: ArrayLike) -> jax.Array:
    """``find`` in jnp, one descent per target.

    At each node the children's running sums are sequential float adds, so a zero-mass
    child repeats its left neighbour's sum exactly and the first child whose running sum exceeds
    the target always has positive mass. A target at or above the total (rounding) gives the
    last item of positive priority. The tree must hold a positive total.

    Each level is one gather of the ``[B, branching]`` children, then elementwise work on its
    columns, which XLA fuses into a kernel or two (a gather per column, or reductions over the
    rows, cost a kernel each: several times slower on CPU).
    """
    levels, b = tree.levels, tree.branching
    targets = jnp.asarray(targets, jnp.float32)
    node = jnp.zeros(targets.shape, jnp.int32)
    for offset, size in reversed(levels):
        masses = level_rows(tree.nodes, offset, size, b)[node]  # [B, b] children of each node
        running = below = below_last = jnp.zeros_like(targets)
        passed = last = jnp.zeros_like(node)
        for j in range(b):
            mass = masses[:, j]
            upper = running + mass
            is_below = upper <= targets  # child j lies wholly below the target
            passed = passed + is_below
            below = jnp.where(is_below, upper, below)
            positive = mass > 0
            last = jnp.where(positive, j, last)
            below_last = jnp.where(positive, running, below_last)
            running = upper
        overflow = passed >= b  # the target is at or above this node's mass (rounding)
        node = node * b + jnp.where(overflow, last, passed)
        targets = targets - jnp.where(overflow, below_last, below)
    return node


def sample(tree: SumTree, key: jax.Array, batch_size: int) -> jax.Array:
    """``[batch_size]`` int32 items drawn stratified: draw ``k`` is ``find((k + u_k) * total /
    batch_size)`` with ``u_k ~ U[0, 1)``, so each of the ``batch_size`` equal segments of the
    total gets one draw and item ``i`` is drawn with probability ``priority(i) / total`` overall.
    The items come out in non-decreasing order.
    """
    return sample_with_priorities(tree, key, batch_size)[0]


def typed_key(key: jax.Array) -> jax.Array:
    """``key`` as a typed key array (a raw uint32 key is taken as the default implementation's)."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(key)


def kernels_draw(key: jax.Array) -> bool:
    """Whether the CPU kernels draw ``jax.random.uniform``'s numbers for the typed ``key``: a
    threefry2x32 key (JAX's default) with ``jax_threefry_partitionable`` (the default since JAX
    0.5)."""
    return str(jax.random.key_impl(key)) == "threefry2x32" and bool(jax.config.jax_threefry_partitionable)  # type: ignore[attr-defined]


def sample_with_priorities(tree: SumTree, key: jax.Array, batch_size: int) -> tuple[jax.Array, jax.Array]:
    """``sample``'s items ``[batch_size]`` int32 and their priorities ``[batch_size]`` float32.

    On CPU, for a threefry2x32 key (JAX's default, with ``jax_threefry_partitionable``), one
    kernel call draws the same uniforms as ``jax.random.uniform`` and descends: XLA:CPU runs
    threefry as a rolled loop of ~5 dependent kernels."""
    key = typed_key(key)

    def portable(nodes, key):
        same = SumTree(nodes, tree.capacity, tree.branching)
        u = jax.random.uniform(key, (batch_size,))
        return find_with_priorities(same, (jnp.arange(batch_size) + u) * (total(same) / batch_size))

    if not kernels_draw(key):
        return portable(tree.nodes, key)

    def on_cpu(nodes, key):
        from jaxdqn.kernels.sum_tree import sample_leaves

        return sample_leaves(nodes, jax.random.key_data(key), batch_size, tree.capacity, tree.branching)

    return dispatch.kernel_or_definition(on_cpu, portable, tree.nodes, key)
