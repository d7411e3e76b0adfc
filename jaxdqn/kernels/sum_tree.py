"""CPU kernels of the sum tree: the whole ``find`` descent, the whole stratified ``sample``
(uniforms included) and the whole ``set``, each one call.

On XLA:CPU every dependent kernel of a program costs a fixed latency whatever its size, so
the jnp versions in ``jaxdqn.replay.sum_tree`` cost their number of levels in kernels (and ``set`` a
scatter and a gather per level). These kernels do the same work as one FFI call each
(``jaxdqn.kernels.numba_ffi``), looping over the trees of any leading batch axes, so they work under
``jax.vmap`` and inside any jitted program. The read-only ``find`` and ``sample`` broadcast
unbatched operands themselves (``vmap_method="expand_dims"``), so many queries of one tree read
it in place; ``set`` gets every operand batched (a shared tree updated per query is a copy per
query anyway). Under a member sharding, XLA gathers the trees onto every device around each
call (correct, at the cost of a copy): it has no partitioning rule for a custom call, so
``jaxdqn.core`` runs its sharded update per device (``core.per_shard``).

``find`` repeats the jnp descent's float32 arithmetic in the same order, so both return the same
items for the same tree; it descends breadth-first, all draws one level at a time, each draw
counting the running sums below its target without a branch (draws that share a node share
its sums), and where a level has more parents than there are draws, each draw's children are
prefetched a few draws ahead, so the cache misses of a large tree overlap. ``sample``
computes ``jax.random.uniform``'s numbers itself (the Threefry-2x32 hash of a threefry key's
data), because XLA:CPU runs threefry as a rolled loop of dependent kernels per round; it then draws
exactly what the jnp path draws. ``set`` updates the tree in place (its
output aliases the input: XLA copies only if the caller keeps the old tree alive); it writes the
leaves in order (the last duplicate wins), then recomputes each touched parent, level by level,
as a fresh sum of its children. The sums may round differently from the jnp path's reductions,
within float32 rounding.

The descent and ``set`` get the default branching (16) as a compile-time constant, so LLVM
unrolls their loops over children and divides by shifts (both faster, ``set`` most); other
branchings run the same code with a
runtime value.

Each kernel is compiled (cached on disk by numba) and registered the first time a program uses
it (``numba_ffi.Target``); ``jaxdqn.replay.sum_tree`` imports this module when it first traces a CPU
program.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numba import njit

from jaxdqn.kernels import numba_ffi
from jaxdqn.kernels.layout import BRANCHING, level_layout

LOOKAHEAD = 16  # draws between the prefetch of a node's children and the draw that reads them


@njit(inline="always")
def pick_child(nodes, first, branching, target):
    """``(child, target left)``: the child of the node whose children start at ``nodes[first]``
    that holds ``target`` (the float32 steps of ``jaxdqn.replay.sum_tree.find_jnp``, in its order)."""
    running = below_last = np.float32(0.0)
    last = 0
    for child in range(branching):
        mass = nodes[first + child]
        upper = running + mass
        if upper > target:  # the first child not wholly below the target
            return child, target - running
        if mass > 0:
            last, below_last = child, running
        running = upper
    return last, target - below_last  # the target is at or above this node's mass (rounding)


@njit(inline="always")
def running_sums(nodes, first, branching, sums):
    """``sums[:branching]`` <- the running sums of the children at ``nodes[first:]``, in
    ``pick_child``'s float32 order (so they are non-decreasing)."""
    running = np.float32(0.0)
    for child in range(branching):
        running = running + nodes[first + child]
        sums[child] = running


@njit(inline="always")
def count_below(sums, branching, target):
    """How many children lie wholly below ``target``: those whose running sum (``running_sums``,
    non-decreasing) is ``<= target``, a prefix of them, counted without a data-dependent branch."""
    passed = 0
    for child in range(branching):
        passed += sums[child] <= target
    return passed


@njit
def descend(nodes, base, offsets, branching, targets, found, priorities):
    """``descend_levels``, the default branching passed as a constant (see the module docstring)."""
    if branching == BRANCHING:
        descend_levels(nodes, base, offsets, BRANCHING, targets, found, priorities)
    else:
        descend_levels(nodes, base, offsets, branching, targets, found, priorities)


@njit(inline="always")
def descend_levels(nodes, base, offsets, branching, targets, found, priorities):
    """``found [B]`` items whose prefix ranges hold ``targets [B]`` (overwritten; may be the
    same array as ``priorities``) in the tree at ``nodes[base:]``, and their ``priorities [B]``;
    ``found`` holds each draw's node on the way down.

    Breadth-first: all draws descend one level before any goes deeper. At each draw its
    children's running sums are computed (once for a run of draws that share a parent: a
    stratified sample's targets are sorted, so on the top levels they often do) and the draw
    counts the sums below its target, without the early exit whose branch mispredicts (slower
    on the levels of more parents than draws). Where a level has
    more parents than there are draws, each draw's children are prefetched ``LOOKAHEAD`` draws
    ahead, so the cache misses of a large tree (a random leaf row of 2**20 is one) overlap
    instead of queueing one after another."""
    count = targets.size
    node = found
    node[:] = 0
    sums = np.empty(branching, np.float32)
    address = nodes.ctypes.data + 4 * base
    top = offsets.size - 1
    for level in range(top, -1, -1):
        start = offsets[level]
        nodes_here = offsets[level + 1] - start if level < top else branching
        deep = nodes_here > count * branching  # more parents than draws: rarely shared
        if deep:
            for draw in range(min(LOOKAHEAD, count)):
                numba_ffi.prefetch(address + 4 * (start + node[draw] * branching))
        previous = -1
        for draw in range(count):
            if deep and draw + LOOKAHEAD < count:
                numba_ffi.prefetch(address + 4 * (start + node[draw + LOOKAHEAD] * branching))
            first = base + start + node[draw] * branching
            if node[draw] != previous:
                running_sums(nodes, first, branching, sums)
                previous = node[draw]
            target = targets[draw]
            child = count_below(sums, branching, target)
            if child < branching:
                targets[draw] = target - (sums[child - 1] if child > 0 else np.float32(0.0))
            else:  # the target is at or above this node's mass (rounding): pick_child's rule
                child, targets[draw] = pick_child(nodes, first, branching, target)
            node[draw] = node[draw] * branching + child
    for draw in range(count):
        priorities[draw] = nodes[base + node[draw]]


def find_handler(frame):
    """``items [..., B] int32`` and their ``priorities [..., B] float32`` from ``nodes [..., N]
    float32`` and ``targets [..., B] float32`` (leading axes broadcast, ``expand_dims``);
    attribute ``[capacity, branching, *level offsets]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = FIND_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    nodes, targets = numba_ffi.arg_f32(frame, 0), numba_ffi.arg_f32(frame, 1)
    found, priorities = numba_ffi.ret_i32(frame, 0), numba_ffi.ret_f32(frame, 1)
    layout = numba_ffi.attr_i64(frame)
    shape, tree_shape, target_shape = (
        numba_ffi.ret_dims(frame, 0),
        numba_ffi.arg_dims(frame, 0),
        numba_ffi.arg_dims(frame, 1),
    )
    lead, num_nodes, batch = shape.size - 1, numba_ffi.last_dim(tree_shape), numba_ffi.last_dim(shape)
    for entry in range(numba_ffi.leading_size(shape, lead)):
        tree = numba_ffi.broadcast_source(shape, tree_shape, entry, lead)
        query = numba_ffi.broadcast_source(shape, target_shape, entry, lead)
        draws = slice(entry * batch, (entry + 1) * batch)
        left = priorities[draws]  # the targets descend in the priorities' place
        left[:] = targets[query * batch : (query + 1) * batch]
        descend(nodes, tree * num_nodes, layout[2:], layout[1], left, found[draws], left)
    return numba_ffi.ok()


WORD = 0xFFFFFFFF
ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


@njit(inline="always")
def threefry_uniform(key_0, key_1, count):
    """``jax.random.uniform(key, (n,))[count]`` for a threefry2x32 key of data ``(key_0,
    key_1)`` with ``jax_threefry_partitionable``: the Threefry-2x32 hash (20 rounds) of the
    counter ``(0, count)``, its two words xor-ed, and their top 23 bits ``m`` as ``m / 2**23``
    (what jax's ``1.m - 1`` bit trick gives, exactly)."""
    keys = (key_0, key_1, key_0 ^ key_1 ^ 0x1BD11BDA)
    x_0, x_1 = (keys[0]) & WORD, (count + keys[1]) & WORD
    for group in range(5):
        for rotation in ROTATIONS[group % 2]:
            x_0 = (x_0 + x_1) & WORD
            x_1 = ((x_1 << rotation) | (x_1 >> (32 - rotation))) & WORD
            x_1 = x_0 ^ x_1
        x_0 = (x_0 + keys[(group + 1) % 3]) & WORD
        x_1 = (x_1 + keys[(group + 2) % 3] + group + 1) & WORD
    return np.float32((x_0 ^ x_1) >> 9) * np.float32(2.0**-23)


@njit
def sample_tree(nodes, base, offsets, branching, key_0, key_1, found, priorities):
    """``found [B]`` items and their ``priorities [B]`` drawn stratified from the tree at
    ``nodes[base:]`` with the threefry2x32 key data ``(key_0, key_1)``: draw ``k`` is ``find((k
    + u_k) * (total / B))``, ``u = jax.random.uniform(key, (B,))``, ``total`` the top level's
    nodes added left to right (``jaxdqn.replay.sum_tree.total``)."""
    batch, top_sums = found.size, np.empty(branching, np.float32)
    running_sums(nodes, base + offsets[offsets.size - 1], branching, top_sums)  # the last is the total
    stratum = top_sums[branching - 1] / np.float32(batch)
    for draw in range(batch):  # the targets descend in the priorities' place
        priorities[draw] = (np.float32(draw) + threefry_uniform(key_0, key_1, draw)) * stratum
    descend(nodes, base, offsets, branching, priorities, found, priorities)


def sample_handler(frame):
    """``items [..., B] int32`` and ``priorities [..., B] float32`` drawn stratified
    (``sample_tree``) from ``nodes [..., N] float32`` with ``key [..., 2] uint32`` (threefry2x32
    key data); attribute ``[capacity, branching, *level offsets]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = SAMPLE_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    nodes, key = numba_ffi.arg_f32(frame, 0), numba_ffi.arg_u32(frame, 1)
    found, priorities = numba_ffi.ret_i32(frame, 0), numba_ffi.ret_f32(frame, 1)
    layout = numba_ffi.attr_i64(frame)
    shape, tree_shape = numba_ffi.ret_dims(frame, 0), numba_ffi.arg_dims(frame, 0)
    key_shape = numba_ffi.arg_dims(frame, 1)
    lead, num_nodes, batch = shape.size - 1, numba_ffi.last_dim(tree_shape), numba_ffi.last_dim(shape)
    for entry in range(numba_ffi.leading_size(shape, lead)):
        tree = numba_ffi.broadcast_source(shape, tree_shape, entry, lead)
        pair = 2 * numba_ffi.broadcast_source(shape, key_shape, entry, lead)
        draws = slice(entry * batch, (entry + 1) * batch)
        key_0, key_1 = np.int64(key[pair]), np.int64(key[pair + 1])
        sample_tree(nodes, tree * num_nodes, layout[2:], layout[1], key_0, key_1, found[draws], priorities[draws])
    return numba_ffi.ok()


@njit(inline="always", fastmath=True)
def children_sum(nodes, first, branching):
    """Sum of ``nodes[first : first + branching]``, in any order (vectorised)."""
    total = np.float32(0.0)
    for child in range(branching):
        total += nodes[first + child]
    return total


@njit(inline="always")
def set_in_tree(out, base, indices, values, capacity, branching, offsets, touched):
    """Write ``values[k]`` to leaf ``indices[k]`` (in order, so the last duplicate wins; an index
    outside ``[0, capacity)`` skips its entry) of the tree at ``out[base:]``, then recompute each
    touched parent, level by level, as a fresh sum of its children (``recompute_parents``, with
    the default branching as a constant). ``touched``: scratch space of ``len(indices)`` int64."""
    used, ordered = 0, True
    for entry in range(indices.size):
        index = indices[entry]
        if 0 <= index < capacity:
            out[base + index] = values[entry]
            ordered = ordered and (used == 0 or touched[used - 1] <= index)
            touched[used] = index
            used += 1
    if not ordered:  # a stratified sample's rows come sorted already
        touched[:used].sort()  # then each level's parents come out ascending too
    if branching == BRANCHING:
        recompute_parents(out, base, used, BRANCHING, offsets, touched)
    else:
        recompute_parents(out, base, used, branching, offsets, touched)


@njit(inline="always")
def recompute_parents(out, base, used, branching, offsets, touched):
    """Recompute, level by level, the parents of the ``used`` ascending leaves in ``touched``
    (overwritten) of the tree at ``out[base:]``, each as a fresh sum of its children."""
    for level in range(offsets.size - 1):
        # touched[:used]: the nodes of `level` that changed, ascending; their distinct parents replace them
        parents, previous = 0, -1
        for position in range(used):
            parent = touched[position] // branching
            if parent != previous:
                first = base + offsets[level] + parent * branching
                out[base + offsets[level + 1] + parent] = children_sum(out, first, branching)
                touched[parents] = parent
                parents += 1
                previous = parent
        used = parents


def set_handler(frame):
    """``out [..., N] float32`` (aliasing ``nodes``) from ``nodes [..., N] float32``,
    ``indices [..., K] int32``, ``values [..., K] float32``; attribute ``[capacity, branching, *level offsets]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = SET_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    nodes, indices, values = numba_ffi.arg_f32(frame, 0), numba_ffi.arg_i32(frame, 1), numba_ffi.arg_f32(frame, 2)
    out = numba_ffi.ret_f32(frame, 0)
    layout = numba_ffi.attr_i64(frame)
    num_nodes, count = (
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 0)),
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 1)),
    )
    numba_ffi.start_from(out, nodes)
    if count == 0:
        return numba_ffi.ok()
    touched = np.empty(count, np.int64)
    for tree in range(indices.size // count):
        entries = slice(tree * count, (tree + 1) * count)
        set_in_tree(out, tree * num_nodes, indices[entries], values[entries], layout[0], layout[1], layout[2:], touched)
    return numba_ffi.ok()


F32, S32, U32 = numba_ffi.F32, numba_ffi.S32, numba_ffi.U32
FIND_CHECK = numba_ffi.call_check("jaxdqn_sum_tree_find", ((F32, 1, 0), (F32, 1, 0)), ((S32, 1, 0), (F32, 1, 0)))
SAMPLE_CHECK = numba_ffi.call_check("jaxdqn_sum_tree_sample", ((F32, 1, 0), (U32, 1, 0)), ((S32, 1, 0), (F32, 1, 0)))
SET_CHECK = numba_ffi.call_check("jaxdqn_sum_tree_set", ((F32, 1, 0), (S32, 1, 0), (F32, 1, 0)), ((F32, 1, 0),))
FIND = numba_ffi.Target("jaxdqn_sum_tree_find", find_handler)
SAMPLE = numba_ffi.Target("jaxdqn_sum_tree_sample", sample_handler)
SET = numba_ffi.Target("jaxdqn_sum_tree_set", set_handler)


def tree_layout(nodes: jax.Array, queries: jax.Array, capacity: int, branching: int) -> np.ndarray:
    """The kernels' attribute ``[capacity, branching, offset of each level]`` (leaves first, as
    ``layout.level_layout``), once the shapes are checked: the kernels trust them, and a wrong
    length would read or write outside the buffers."""
    levels = level_layout(capacity, branching)
    offset, size = levels[-1]
    if nodes.shape[-1:] != (offset + size,) or nodes.shape[:-1] != queries.shape[:-1]:
        raise ValueError(
            f"nodes of shape {nodes.shape} do not fit a tree over capacity={capacity} with branching={branching} "
            f"and queries of shape {queries.shape}: need [..., {offset + size}] with the same leading axes."
        )
    return np.array([capacity, branching, *(offset for offset, _ in levels)], np.int64)


def find_leaves(nodes: jax.Array, targets: jax.Array, capacity: int, branching: int) -> tuple[jax.Array, jax.Array]:
    """``(items, priorities)``, each ``[..., B]``, of ``targets [..., B]`` in the trees
    ``nodes [..., num_nodes]`` (``jaxdqn.replay.sum_tree.find``)."""
    shapes = (jax.ShapeDtypeStruct(targets.shape, jnp.int32), jax.ShapeDtypeStruct(targets.shape, jnp.float32))
    call = jax.ffi.ffi_call(FIND.name, shapes, vmap_method="expand_dims")
    items, priorities = call(nodes, targets, layout=tree_layout(nodes, targets, capacity, branching))
    return items, priorities


def sample_leaves(
    nodes: jax.Array, key_data: jax.Array, batch_size: int, capacity: int, branching: int
) -> tuple[jax.Array, jax.Array]:
    """``(items, priorities)``, each ``[..., batch_size]``, drawn stratified from the trees
    ``nodes [..., num_nodes]`` with threefry2x32 key data ``key_data [..., 2] uint32``
    (``jaxdqn.replay.sum_tree.sample``)."""
    if key_data.shape[-1:] != (2,) or key_data.dtype != jnp.uint32:
        raise ValueError(
            f"key data of shape {key_data.shape} and dtype {key_data.dtype}: need [..., 2] uint32 (threefry2x32)."
        )
    layout = tree_layout(nodes, key_data, capacity, branching)
    draws = (*nodes.shape[:-1], batch_size)
    shapes = (jax.ShapeDtypeStruct(draws, jnp.int32), jax.ShapeDtypeStruct(draws, jnp.float32))
    call = jax.ffi.ffi_call(SAMPLE.name, shapes, vmap_method="expand_dims")
    items, priorities = call(nodes, key_data, layout=layout)
    return items, priorities


def set_leaves(nodes: jax.Array, indices: jax.Array, values: jax.Array, capacity: int, branching: int) -> jax.Array:
    """``nodes [..., num_nodes]`` with leaves ``indices [..., K]`` set to ``values [..., K]`` and
    their parents recomputed, in place (``jaxdqn.replay.sum_tree.set``)."""
    shape = jax.ShapeDtypeStruct(nodes.shape, jnp.float32)
    call = jax.ffi.ffi_call(SET.name, shape, vmap_method="broadcast_all", input_output_aliases={0: 0})
    return call(nodes, indices, values, layout=tree_layout(nodes, indices, capacity, branching))
