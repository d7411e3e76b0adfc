"""CPU kernels of the replay: the transitions that start at sampled rows (with prioritised
sampling, the draw of those rows too), the priority refresh of ``update_priorities`` and the
windowed ``sync``, one call each.

``jaxdqn.replay.samplers`` builds each sampled transition from 1-step rows: the window's info records
(action, reward, flag bits: one 12-byte record a row, so one cache line), its return and
discount, the observations at both of its ends and the importance weights. In jnp that is a
chain of about a dozen dependent gathers and fusions, and XLA:CPU pays a fixed latency for each
whatever its size, so on CPU ``transitions_handler`` does the whole walk in one FFI call
(``jaxdqn.kernels.numba_ffi``), and ``prioritized_sample_handler`` first draws the rows from the
sum tree in the same call (``jaxdqn.kernels.sum_tree.sample_tree``; one call does less work than
two). ``refresh_handler`` likewise computes the new priorities, keeps those of rows whose leaf is
positive (valid as of the last sync), writes the sum tree in place (``jaxdqn.kernels.sum_tree``)
and the running max; ``sync_handler`` gives the newest rows the running max (0 where not
sampleable) the same way. All loop over any leading batch axes, so they work under ``jax.vmap``
and inside any jitted program; the sampling kernels broadcast unbatched operands themselves
(``vmap_method="expand_dims"``), so many keys sampling one buffer read it in place.

The kernels repeat the jnp rules step for step (``jaxdqn.replay.samplers``' ``window_jnp`` and
``importance_weights``, ``jaxdqn.replay.ring``'s ``row_valid``, ``jaxdqn.replay.priorities``' ``refresh_jnp``)
and their float32 arithmetic in the same order; observations of any dtype and shape are copied
as bytes. Each draw's rows are prefetched a few draws ahead, so the cache misses of a large
buffer overlap. Frame-stacked buffers keep the jnp path for sampling (their stacks are rebuilt from earlier rows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numba import njit

from jaxdqn.kernels import numba_ffi
from jaxdqn.kernels import sum_tree as sum_tree_kernels
from jaxdqn.kernels.layout import (
    CURSOR_COUNT,
    CURSOR_MAX_PRIORITY,
    INFO_ACTION,
    INFO_FIELDS,
    INFO_FLAGS,
    INFO_REWARD,
    RESET,
    TERMINATED,
    TRUNCATED,
)

LOOKAHEAD = 16  # draws between the prefetch of a draw's rows and the draw that reads them
INFO_BYTES = 4 * INFO_FIELDS  # one row's info record: action, reward, flag bits (float32 each)


@njit(inline="always")
def record(info, row, field):
    """Field ``field`` (``jaxdqn.kernels.layout.INFO_*``) of row ``row``'s record in ``info [C*E*3]``."""
    return info[INFO_FIELDS * row + field]


@njit(inline="always")
def wrap(position, size):
    """``position % size`` for ``0 <= position < 2 * size``, without a division: a window's
    rows step ``E`` rows on from their start, and with every ``%`` and ``//`` of a draw but one
    written this way a sample spends less time in integer division."""
    return position - size if position >= size else position


@njit(inline="always")
def prefetch_window(obs, info, row, buffer_rows, num_envs, n_step, row_bytes):
    """Prefetch what the window from buffer row ``row`` reads: its rows' info records and the
    observations at its start and at its likely end (``n_step`` rows on), from the addresses
    ``obs`` and ``info`` of a buffer of ``buffer_rows`` rows; any address is safe to prefetch."""
    numba_ffi.prefetch(obs + row * row_bytes)
    numba_ffi.prefetch(obs + wrap(row + n_step * num_envs, buffer_rows) * row_bytes)
    at = row
    for _ in range(n_step):
        numba_ffi.prefetch(info + INFO_BYTES * at)
        at = wrap(at + num_envs, buffer_rows)


@njit
def assemble_transitions(ring, count, rows, priority, exponent, gamma, n_step, outputs):
    """One buffer's n-step transitions from rows ``rows [B]`` (``slot * E + env``) drawn with
    probabilities proportional to ``priority [B]`` (``jaxdqn.replay.samplers``' ``window_jnp`` and
    ``importance_weights``, step for step).

    ``ring``: ``(obs address, info [C*E*3] float32, capacity, envs, bytes per observation)`` of
    the buffer holding ``count`` written steps (``info``: each row's action, reward and flag
    bits); ``outputs``: ``(obs_tm1 address, a_tm1 [B], r_t [B], discount_t [B], obs_t address,
    weight [B])``; ``weight`` may be ``priority`` itself (each weight replaces its own
    priority). Step ``j`` of a window is row ``row + j * E`` (``wrap``-ped onto the ring)."""
    obs, info, capacity, num_envs, row_bytes = ring
    obs_tm1, a_tm1, r_t, discount_t, obs_t, weight = outputs
    records = info.ctypes.data
    batch, buffer_rows, newest = rows.size, capacity * num_envs, (count - 1) % capacity
    smallest = np.float32(np.inf)
    for draw in range(batch):
        if priority[draw] > 0:
            smallest = min(smallest, priority[draw])
    for ahead in range(min(LOOKAHEAD, batch)):
        prefetch_window(obs, records, rows[ahead], buffer_rows, num_envs, n_step, row_bytes)
    for draw in range(batch):
        if draw + LOOKAHEAD < batch:
            prefetch_window(obs, records, rows[draw + LOOKAHEAD], buffer_rows, num_envs, n_step, row_bytes)
        p = priority[draw]
        weight[draw] = (p / smallest) ** -exponent if p > 0 else np.float32(0.0)
        row = min(max(rows[draw], 0), buffer_rows - 1)  # clamped, as XLA's gathers clamp
        slot = row // num_envs
        available = newest - slot + (capacity if slot > newest else 0)  # rows written after the start row
        ret, discount, length, at = np.float32(0.0), np.float32(1.0), 0, row
        for _ in range(min(n_step, available)):
            bits = int(record(info, at, INFO_FLAGS))
            if bits & RESET:
                break
            ret = ret + discount * record(info, at, INFO_REWARD)
            length += 1
            discount = discount * gamma * np.float32(0.0 if bits & TERMINATED else 1.0)
            if bits & (TERMINATED | TRUNCATED):
                break
            at = wrap(at + num_envs, buffer_rows)
        a_tm1[draw], r_t[draw], discount_t[draw] = np.int32(record(info, row, INFO_ACTION)), ret, discount
        end = wrap(row + length * num_envs, buffer_rows)
        numba_ffi.copy_bytes(obs_tm1 + draw * row_bytes, obs + row * row_bytes, row_bytes)
        numba_ffi.copy_bytes(obs_t + draw * row_bytes, obs + end * row_bytes, row_bytes)


@njit(inline="always")
def observation_bytes(obs_dims, lead, itemsize):
    """Bytes of one stored observation of a ring ``obs [*lead axes, C, E, *obs]``."""
    size = itemsize
    for axis in range(lead + 2, obs_dims.size):
        size *= obs_dims[axis]
    return size


@njit(inline="always")
def ring_of(frame, read, capacity, num_envs, row_bytes):
    """``assemble_transitions``'s ``ring`` from the call's operands 0-1 (``obs [..., C, E,
    *obs]``, ``info [..., C, E, 3]``), at their batch entries ``read[0:2]``."""
    rows = capacity * num_envs
    return (
        numba_ffi.arg_address(frame, 0) + read[0] * rows * row_bytes,
        numba_ffi.arg_f32(frame, 1)[INFO_FIELDS * read[1] * rows : INFO_FIELDS * (read[1] + 1) * rows],
        capacity,
        num_envs,
        row_bytes,
    )


@njit(inline="always")
def outputs_of(frame, entry, batch, row_bytes, weight_result):
    """``assemble_transitions``'s ``outputs`` for the call's batch entry ``entry``: results 0-4
    (``obs_tm1 [..., B, *obs]``, ``a_tm1``, ``r_t``, ``discount_t [..., B]``, ``obs_t``) and the
    weights, result ``weight_result``."""
    draws = slice(entry * batch, (entry + 1) * batch)
    return (
        numba_ffi.ret_address(frame, 0) + entry * batch * row_bytes,
        numba_ffi.ret_i32(frame, 1)[draws],
        numba_ffi.ret_f32(frame, 2)[draws],
        numba_ffi.ret_f32(frame, 3)[draws],
        numba_ffi.ret_address(frame, 4) + entry * batch * row_bytes,
        numba_ffi.ret_f32(frame, weight_result)[draws],
    )


@njit(inline="always")
def batch_entries(frame, shape, entry, lead, read):
    """``read[k]`` <- the batch entry of operand ``k`` that the call's entry ``entry`` reads
    (``vmap_method="expand_dims"``: batch axes of length 1 broadcast)."""
    for operand in range(read.size):
        read[operand] = numba_ffi.broadcast_source(shape, numba_ffi.arg_dims(frame, operand), entry, lead)


def transitions_handler(frame):
    """``obs_tm1 [..., B, *obs]``, ``a_tm1 [..., B] int32``, ``r_t``, ``discount_t [..., B]
    float32``, ``obs_t [..., B, *obs]``, ``weight [..., B] float32`` from ``obs [..., C, E,
    *obs]``, ``info [..., C, E, 3] float32`` (action, reward, flag bits), ``cursor [..., W]
    int32`` (its first entry the count of written steps),
    ``rows [..., B] int32`` (``slot * E + env``), ``priority
    [..., B] float32``, ``beta [...]`` and ``gamma [...] float32``; attribute ``[capacity C,
    envs E, n_step, bytes per observation element]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = TRANSITIONS_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    layout = numba_ffi.attr_i64(frame)
    capacity, num_envs, n_step = layout[0], layout[1], layout[2]
    cursor, rows, priority = numba_ffi.arg_i32(frame, 2), numba_ffi.arg_i32(frame, 3), numba_ffi.arg_f32(frame, 4)
    beta, gamma = numba_ffi.arg_f32(frame, 5), numba_ffi.arg_f32(frame, 6)
    width = numba_ffi.last_dim(numba_ffi.arg_dims(frame, 2))
    shape = numba_ffi.ret_dims(frame, 1)  # [..., B]: the call's batch axes, then the draws
    lead, batch = shape.size - 1, numba_ffi.last_dim(shape)
    row_bytes = observation_bytes(numba_ffi.arg_dims(frame, 0), lead, layout[3])
    read = np.empty(7, np.int64)
    for entry in range(numba_ffi.leading_size(shape, lead)):
        batch_entries(frame, shape, entry, lead, read)
        assemble_transitions(
            ring_of(frame, read, capacity, num_envs, row_bytes),
            cursor[read[2] * width + CURSOR_COUNT],
            rows[read[3] * batch : (read[3] + 1) * batch],
            priority[read[4] * batch : (read[4] + 1) * batch],
            beta[read[5]],
            gamma[read[6]],
            n_step,
            outputs_of(frame, entry, batch, row_bytes, 5),
        )
    return numba_ffi.ok()


def prioritized_sample_handler(frame):
    """``transitions_handler``'s results (``weight`` last) with ``index [..., B] int32`` before
    ``weight``, for the rows drawn stratified (``jaxdqn.kernels.sum_tree.sample_tree``) from the ring's
    sum tree, one call: from ``obs``, ``info``, ``cursor`` (as there),
    ``nodes [..., N] float32``, ``key [..., 2] uint32`` (threefry2x32 key data), ``beta [...]``
    and ``gamma [...] float32``; attribute ``[C, E, n_step, bytes per observation
    element, *tree layout]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = PRIORITIZED_SAMPLE_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    layout = numba_ffi.attr_i64(frame)
    capacity, num_envs, n_step, tree = layout[0], layout[1], layout[2], layout[4:]
    cursor, nodes, key = numba_ffi.arg_i32(frame, 2), numba_ffi.arg_f32(frame, 3), numba_ffi.arg_u32(frame, 4)
    width = numba_ffi.last_dim(numba_ffi.arg_dims(frame, 2))
    beta, gamma = numba_ffi.arg_f32(frame, 5), numba_ffi.arg_f32(frame, 6)
    index, weight = numba_ffi.ret_i32(frame, 5), numba_ffi.ret_f32(frame, 6)
    shape = numba_ffi.ret_dims(frame, 1)
    lead, batch = shape.size - 1, numba_ffi.last_dim(shape)
    row_bytes = observation_bytes(numba_ffi.arg_dims(frame, 0), lead, layout[3])
    num_nodes = numba_ffi.last_dim(numba_ffi.arg_dims(frame, 3))
    read = np.empty(7, np.int64)
    for entry in range(numba_ffi.leading_size(shape, lead)):
        batch_entries(frame, shape, entry, lead, read)
        draws = slice(entry * batch, (entry + 1) * batch)
        key_0, key_1 = np.int64(key[2 * read[4]]), np.int64(key[2 * read[4] + 1])
        # the priorities of the draws go where their weights will: each weight replaces its own
        sum_tree_kernels.sample_tree(
            nodes, read[3] * num_nodes, tree[2:], tree[1], key_0, key_1, index[draws], weight[draws]
        )
        assemble_transitions(
            ring_of(frame, read, capacity, num_envs, row_bytes),
            cursor[read[2] * width + CURSOR_COUNT],
            index[draws],
            weight[draws],
            beta[read[5]],
            gamma[read[6]],
            n_step,
            outputs_of(frame, entry, batch, row_bytes, 6),
        )
    return numba_ffi.ok()


@njit(inline="always")
def row_valid(info, first_row, count, capacity, num_envs, history, row):
    """Whether buffer row ``row`` (``slot * E + env``) can start a transition: ``jaxdqn.replay.ring``'s
    ``row_valid`` (written, with a successor, not a RESET row, and with its stack's rows stored)."""
    if not 0 <= row < capacity * num_envs:
        return False
    slot = row // num_envs
    if slot >= min(count, capacity) or ((count - 1) % capacity - slot) % capacity < 1:
        return False
    if int(record(info, first_row + row, INFO_FLAGS)) & RESET:
        return False
    age = (slot - count) % capacity if count > capacity else slot  # stored rows written before it
    return history == 0 or count <= capacity or age >= history


@njit(inline="always")
def prefetch_leaves(out, tree_base, index, capacity):
    """Start loading the leaves ``index [K]`` (clamped) of the tree at ``out[tree_base:]``."""
    for at in range(index.size):
        numba_ffi.prefetch(out.ctypes.data + 4 * (tree_base + min(max(index[at], 0), capacity - 1)))


def refresh_handler(frame):
    """``nodes_out [..., N]`` (aliasing ``nodes``) and ``cursor_out [..., 3]`` (aliasing
    ``cursor``) from ``nodes [..., N] float32``, ``cursor [..., 3] int32`` (``ReplayState.cursor``:
    its entry 2 holds the running max priority's float32 bits), ``index [..., K] int32``, ``td
    [..., K] float32``, ``alpha`` and ``eps [...] float32``: the leaves ``index`` that are
    positive get ``(|td| + eps)**alpha`` where that is finite, and the max follows; attribute
    ``[*tree layout]``. Which leaves are positive is read before any is written, so a duplicate
    index sees the tree as it came in."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = REFRESH_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    tree = numba_ffi.attr_i64(frame)
    capacity = tree[0]
    nodes, index, td = numba_ffi.arg_f32(frame, 0), numba_ffi.arg_i32(frame, 2), numba_ffi.arg_f32(frame, 3)
    alpha, eps = numba_ffi.arg_f32(frame, 4), numba_ffi.arg_f32(frame, 5)
    out, cursor_out = numba_ffi.ret_f32(frame, 0), numba_ffi.ret_i32(frame, 1)
    numba_ffi.start_from(out, nodes)
    numba_ffi.start_from(cursor_out, numba_ffi.arg_i32(frame, 1))
    running_max = numba_ffi.ret_f32(frame, 1)  # the cursor's words read as float32
    num_nodes, entries, width = (
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 0)),
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 2)),
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 1)),
    )
    leaves, fresh = np.empty(entries, np.int64), np.empty(entries, np.float32)
    touched = np.empty(entries, np.int64)
    for buffer in range(alpha.size):
        largest, base = running_max[buffer * width + CURSOR_MAX_PRIORITY], buffer * num_nodes
        rows = index[buffer * entries : (buffer + 1) * entries]
        prefetch_leaves(out, base, rows, capacity)
        for entry in range(entries):
            fresh[entry] = priority = (abs(td[buffer * entries + entry]) + eps[buffer]) ** alpha[buffer]
            row = rows[entry]
            usable = np.isfinite(priority) and 0 <= row < capacity and out[base + row] > 0
            leaves[entry] = row if usable else -1
            if usable:
                largest = max(largest, priority)
        running_max[buffer * width + CURSOR_MAX_PRIORITY] = largest
        sum_tree_kernels.set_in_tree(out, base, leaves, fresh, capacity, tree[1], tree[2:], touched)
    return numba_ffi.ok()


def sync_handler(frame):
    """``nodes_out [..., N]`` (aliasing ``nodes``) from ``nodes [..., N] float32``, ``info [...,
    C, E, 3] float32``, ``cursor [..., 3] int32`` (``ReplayState.cursor``: the count of written
    steps, the last sync's, the running max priority's float32 bits) and ``index [..., K]
    int32``: leaves ``index`` get the running max priority where the row is valid and 0 where it is not
    (``jaxdqn.replay.priorities``' windowed ``sync``); a negative index skips its entry; attribute ``[C, E,
    frame history, *tree layout]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    error = SYNC_CHECK(frame)
    if numba_ffi.failed(error):
        return error
    layout = numba_ffi.attr_i64(frame)
    capacity, num_envs, history, tree = layout[0], layout[1], layout[2], layout[3:]
    nodes, info, cursor = numba_ffi.arg_f32(frame, 0), numba_ffi.arg_f32(frame, 1), numba_ffi.arg_i32(frame, 2)
    index, running_max = numba_ffi.arg_i32(frame, 3), numba_ffi.arg_f32(frame, 2)  # the cursor as float32 words
    width = numba_ffi.last_dim(numba_ffi.arg_dims(frame, 2))
    out = numba_ffi.ret_f32(frame, 0)
    numba_ffi.start_from(out, nodes)
    num_nodes, entries = (
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 0)),
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 3)),
    )
    fresh, touched = np.empty(entries, np.float32), np.empty(entries, np.int64)
    for buffer in range(cursor.size // width):
        first_row, count = buffer * capacity * num_envs, cursor[buffer * width + CURSOR_COUNT]
        largest = running_max[buffer * width + CURSOR_MAX_PRIORITY]
        rows = index[buffer * entries : (buffer + 1) * entries]
        for at in range(rows.size):
            row = first_row + min(max(rows[at], 0), capacity * num_envs - 1)
            numba_ffi.prefetch(info.ctypes.data + INFO_BYTES * row)
        prefetch_leaves(out, buffer * num_nodes, rows, capacity * num_envs)
        for entry in range(entries):
            valid = row_valid(info, first_row, count, capacity, num_envs, history, rows[entry])
            fresh[entry] = largest if valid else np.float32(0.0)
        sum_tree_kernels.set_in_tree(out, buffer * num_nodes, rows, fresh, tree[0], tree[1], tree[2:], touched)
    return numba_ffi.ok()


# each buffer's (dtype, own rank, whether the rank is a minimum): see numba_ffi.call_check
F32, S32, U32, ANY = numba_ffi.F32, numba_ffi.S32, numba_ffi.U32, numba_ffi.ANY
RING = ((ANY, 2, 1), (F32, 3, 0), (S32, 1, 0))  # obs [C, E, *obs], info [C, E, 3], cursor [W]
SCALARS = ((F32, 0, 0), (F32, 0, 0))  # beta, gamma
DRAWN = ((ANY, 1, 1), (S32, 1, 0), (F32, 1, 0), (F32, 1, 0), (ANY, 1, 1))  # obs_tm1, a_tm1, r_t, discount_t, obs_t
ROWS = (S32, 1, 0), (F32, 1, 0)  # rows or index [B] int32; priority or weight [B] float32
TRANSITIONS_CHECK = numba_ffi.call_check("jaxdqn_replay_transitions", (*RING, *ROWS, *SCALARS), (*DRAWN, ROWS[1]))
PRIORITIZED_SAMPLE_CHECK = numba_ffi.call_check(
    "jaxdqn_replay_prioritized_sample", (*RING, (F32, 1, 0), (U32, 1, 0), *SCALARS), (*DRAWN, *ROWS)
)
REFRESH_CHECK = numba_ffi.call_check(
    "jaxdqn_replay_refresh_priorities",
    ((F32, 1, 0), (S32, 1, 0), (S32, 1, 0), (F32, 1, 0), (F32, 0, 0), (F32, 0, 0)),
    ((F32, 1, 0), (S32, 1, 0)),
)
SYNC_CHECK = numba_ffi.call_check(
    "jaxdqn_replay_sync_priorities", ((F32, 1, 0), (F32, 3, 0), (S32, 1, 0), (S32, 1, 0)), ((F32, 1, 0),)
)
TRANSITIONS = numba_ffi.Target("jaxdqn_replay_transitions", transitions_handler)
PRIORITIZED_SAMPLE = numba_ffi.Target("jaxdqn_replay_prioritized_sample", prioritized_sample_handler)
REFRESH = numba_ffi.Target("jaxdqn_replay_refresh_priorities", refresh_handler)
SYNC = numba_ffi.Target("jaxdqn_replay_sync_priorities", sync_handler)


def check_info(info) -> None:
    """Raise unless ``info`` is a ring's ``[C, E, 3]`` float32 records (the kernels trust the
    shapes)."""
    if info.ndim != 3 or info.shape[2] != 3 or info.dtype != jnp.float32:
        raise ValueError(
            f"info of shape {info.shape} and dtype {info.dtype} is not a ring's records: "
            f"need float32 [C, E, 3] (action, reward, flags)."
        )


def check_ring(obs, info) -> None:
    """Raise unless ``obs [C, E, *obs]`` and ``info [C, E, 3]`` (``check_info``) are one ring."""
    check_info(info)
    if obs.shape[:2] != info.shape[:2]:
        raise ValueError(f"obs of shape {obs.shape} does not fit a ring of info {info.shape}: need obs [C, E, ...].")


def transition_shapes(obs, batch_size: int) -> tuple:
    """The result shapes ``(obs_tm1, a_tm1, r_t, discount_t, obs_t)`` of ``batch_size`` draws from
    the ring ``obs [C, E, *obs]``."""
    frames = jax.ShapeDtypeStruct((batch_size, *obs.shape[2:]), obs.dtype)
    scalars = jax.ShapeDtypeStruct((batch_size,), jnp.float32)
    return frames, jax.ShapeDtypeStruct((batch_size,), jnp.int32), scalars, scalars, frames


def n_step_transitions(obs, info, cursor, rows, priority, beta, gamma, n_step: int):
    """``(obs_tm1, a_tm1, r_t, discount_t, obs_t, weight)`` of the n-step windows that start at
    buffer rows ``rows [B]`` (``slot * E + env``) of one ring ``obs [C, E, *obs]``, ``info [C, E,
    3]`` holding ``cursor[0]`` written steps (``cursor [W] int32``: ``ReplayState.cursor``),
    drawn with probabilities proportional to ``priority [B]`` (``jaxdqn.replay.samplers``'
    ``window_jnp`` and ``importance_weights``)."""
    check_ring(obs, info)
    if rows.ndim != 1 or priority.shape != rows.shape:
        raise ValueError(f"rows of shape {rows.shape} and priority of shape {priority.shape} must be one same axis.")
    weight = jax.ShapeDtypeStruct(rows.shape, jnp.float32)
    call = jax.ffi.ffi_call(
        TRANSITIONS.name, (*transition_shapes(obs, rows.shape[0]), weight), vmap_method="expand_dims"
    )
    layout = np.array([*info.shape[:2], n_step, np.dtype(obs.dtype).itemsize], np.int64)
    scalars_in = (check_cursor(cursor), rows.astype(jnp.int32), priority.astype(jnp.float32))
    return call(obs, info, *scalars_in, jnp.float32(beta), jnp.float32(gamma), layout=layout)


def prioritized_transitions(obs, info, cursor, tree, key_data, beta, gamma, n_step: int, batch_size: int):
    """``(obs_tm1, a_tm1, r_t, discount_t, obs_t, index, weight)``: ``batch_size`` rows drawn
    stratified from the ring's sum tree ``tree`` with threefry2x32 key data ``key_data [2]
    uint32`` (``jaxdqn.replay.sum_tree.sample_with_priorities``), and their ``n_step_transitions``, in
    one call."""
    check_ring(obs, info)
    check_tree(tree, info)
    tree_layout = sum_tree_kernels.tree_layout(tree.nodes, key_data, tree.capacity, tree.branching)
    draws = (jax.ShapeDtypeStruct((batch_size,), jnp.int32), jax.ShapeDtypeStruct((batch_size,), jnp.float32))
    call = jax.ffi.ffi_call(
        PRIORITIZED_SAMPLE.name, (*transition_shapes(obs, batch_size), *draws), vmap_method="expand_dims"
    )
    layout = np.array([*info.shape[:2], n_step, np.dtype(obs.dtype).itemsize, *tree_layout], np.int64)
    scalars = [jnp.asarray(value, jnp.float32) for value in (beta, gamma)]
    return call(obs, info, check_cursor(cursor), tree.nodes, key_data, *scalars, layout=layout)


def check_cursor(cursor, prioritized: bool = False) -> jax.Array:
    """``cursor``, once it is checked to be a ``ReplayState.cursor``: ``[W]`` int32, the count of
    written steps first, and with ``prioritized`` ``W = 3`` (the last sync's count, the running
    max priority's float32 bits)."""
    cursor = jnp.asarray(cursor)
    if cursor.ndim != 1 or cursor.dtype != jnp.int32 or (prioritized and cursor.shape != (3,)):
        need = "[3] int32 (count, synced, max priority bits)" if prioritized else "[W] int32, the count first"
        raise ValueError(f"cursor of shape {cursor.shape} and dtype {cursor.dtype}: need {need}.")
    return cursor


def check_tree(tree, info) -> None:
    """Raise unless the sum tree ``tree`` has one leaf per row of the ring of ``info [C, E, 3]``."""
    capacity, num_envs = info.shape[:2]
    if tree.capacity != capacity * num_envs:
        raise ValueError(
            f"a tree over {tree.capacity} rows does not fit a ring of info {info.shape}: "
            f"need one leaf per row, C * E = {capacity * num_envs}."
        )


def refresh_priorities(tree, cursor, index, td, alpha, eps):
    """``(nodes, cursor)`` after the positive leaves ``index [K]`` of the sum tree ``tree`` take
    ``(|td| + eps)**alpha`` where that is finite and the running max in ``cursor [3]`` follows
    (``jaxdqn.replay.priorities``' ``update_priorities``), both updated in place."""
    if index.ndim != 1 or td.shape != index.shape:
        raise ValueError(f"index of shape {index.shape} and td of shape {td.shape} must be the same one axis.")
    layout = sum_tree_kernels.tree_layout(tree.nodes, index, tree.capacity, tree.branching)
    cursor = check_cursor(cursor, prioritized=True)
    shapes = (jax.ShapeDtypeStruct(tree.nodes.shape, jnp.float32), jax.ShapeDtypeStruct((3,), jnp.int32))
    call = jax.ffi.ffi_call(REFRESH.name, shapes, vmap_method="broadcast_all", input_output_aliases={0: 0, 1: 1})
    scalars = [jnp.asarray(value, jnp.float32) for value in (alpha, eps)]
    return call(tree.nodes, cursor, index.astype(jnp.int32), td.astype(jnp.float32), *scalars, layout=layout)


def sync_priorities(tree, info, cursor, index, history: int):
    """``nodes`` after leaves ``index [K]`` (negative: skipped) of the sum tree ``tree`` over the
    ring of ``info [C, E, 3]`` holding ``cursor[0]`` steps take the running max priority of
    ``cursor [3]`` where the row is valid and 0 where not (``jaxdqn.replay.priorities``' windowed ``sync``),
    updated in place."""
    check_info(info)
    check_tree(tree, info)
    if index.ndim != 1:
        raise ValueError(f"index of shape {index.shape} must have one axis.")
    layout = sum_tree_kernels.tree_layout(tree.nodes, index, tree.capacity, tree.branching)
    shape = jax.ShapeDtypeStruct(tree.nodes.shape, jnp.float32)
    call = jax.ffi.ffi_call(SYNC.name, shape, vmap_method="broadcast_all", input_output_aliases={0: 0})
    operands = (tree.nodes, info, check_cursor(cursor, prioritized=True), index.astype(jnp.int32))
    return call(*operands, layout=np.array([*info.shape[:2], history, *layout], np.int64))
