"""CPU kernels of the replay: the transitions that start at sampled rows, and the priority
refresh of ``update_priorities``, one call each.

``jaxdqn.replay`` builds each sampled transition from 1-step rows: the window's flags and
rewards, its return and discount, the observations at both of its ends and the importance
weights. In jnp that is a chain of about a dozen dependent gathers and fusions, and XLA:CPU pays
~3-6 us of latency for each whatever its size, so on CPU ``transitions_handler`` does the whole
walk in one FFI call (``jaxdqn.numba_ffi``); ``refresh_handler`` likewise computes the new
priorities, checks each row's validity, writes the sum tree in place (``sum_tree_kernels``) and
the running max. Both loop over any leading batch axes, so they work under ``jax.vmap`` and
inside any jitted program; the transitions broadcast unbatched operands themselves
(``vmap_method="expand_dims"``), so many keys sampling one buffer read it in place.

The kernels repeat the jnp rules step for step (``jaxdqn.replay``'s ``window_jnp``,
``importance_weights``, ``row_valid`` and ``refresh_jnp``) and their float32 arithmetic in the
same order; observations of any dtype and shape are copied as bytes. Each draw's rows are
prefetched a few draws ahead, so the cache misses of a large buffer overlap. Frame-stacked
buffers keep the jnp path for sampling (their stacks are rebuilt from earlier rows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numba import njit

from jaxdqn import numba_ffi, sum_tree_kernels

# the flag bits of jaxdqn.replay (restated: this module must not import it, it imports this one)
TERMINATED, TRUNCATED, RESET = 1, 2, 4
LOOKAHEAD = 16  # draws between the prefetch of a draw's rows and the draw that reads them


@njit(inline="always")
def prefetch_window(storage, row, capacity, num_envs, n_step, row_bytes):
    """Prefetch what the window from buffer row ``row`` reads: its rows' flags and rewards, its
    action, and the observations at its start and at its likely end (``n_step`` rows on).
    ``storage``: the addresses of the buffer's ``(obs, action, reward, flags)``; any address is
    safe to prefetch."""
    obs, action, reward, flags = storage
    slot, env = row // num_envs, row % num_envs
    numba_ffi.prefetch(action + 4 * row)
    numba_ffi.prefetch(obs + row * row_bytes)
    numba_ffi.prefetch(obs + (((slot + n_step) % capacity) * num_envs + env) * row_bytes)
    for step in range(n_step):
        at = ((slot + step) % capacity) * num_envs + env
        numba_ffi.prefetch(reward + 4 * at)
        numba_ffi.prefetch(flags + at)


def transitions_handler(frame):
    """``obs_tm1 [..., B, *obs]``, ``a_tm1 [..., B] int32``, ``r_t``, ``discount_t [..., B]
    float32``, ``obs_t [..., B, *obs]``, ``weight [..., B] float32`` from ``obs [..., C, E,
    *obs]``, ``action [..., C, E] int32``, ``reward [..., C, E] float32``, ``flags [..., C, E]
    uint8``, ``count [...] int32``, ``rows [..., B] int32`` (``slot * E + env``), ``priority
    [..., B] float32``, ``beta [...]`` and ``gamma [...] float32``; attribute ``[capacity C,
    envs E, n_step, bytes per observation element]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    layout = numba_ffi.attr_i64(frame)
    capacity, num_envs, n_step, itemsize = layout[0], layout[1], layout[2], layout[3]
    obs = numba_ffi.arg_address(frame, 0)
    action, reward, flags = numba_ffi.arg_i32(frame, 1), numba_ffi.arg_f32(frame, 2), numba_ffi.arg_u8(frame, 3)
    count, rows, priority = numba_ffi.arg_i32(frame, 4), numba_ffi.arg_i32(frame, 5), numba_ffi.arg_f32(frame, 6)
    beta, gamma = numba_ffi.arg_f32(frame, 7), numba_ffi.arg_f32(frame, 8)
    obs_tm1, a_tm1 = numba_ffi.ret_address(frame, 0), numba_ffi.ret_i32(frame, 1)
    r_t, discount_t, obs_t = numba_ffi.ret_f32(frame, 2), numba_ffi.ret_f32(frame, 3), numba_ffi.ret_address(frame, 4)
    weight = numba_ffi.ret_f32(frame, 5)
    shape = numba_ffi.ret_dims(frame, 1)  # [..., B]: the call's batch axes, then the draws
    lead, batch = shape.size - 1, numba_ffi.last_dim(shape)
    buffer_rows = capacity * num_envs
    obs_shape = numba_ffi.arg_dims(frame, 0)  # [..., C, E, *obs]
    row_bytes = itemsize  # of one observation
    for axis in range(lead + 2, obs_shape.size):
        row_bytes *= obs_shape[axis]
    read = np.empty(9, np.int64)  # the batch entry of each operand that a call's entry reads
    for entry in range(numba_ffi.leading_size(shape, lead)):
        for operand in range(9):  # batch axes of length 1 broadcast
            read[operand] = numba_ffi.broadcast_source(shape, numba_ffi.arg_dims(frame, operand), entry, lead)
        obs_row, action_row, reward_row, flags_row = (
            read[0] * buffer_rows,
            read[1] * buffer_rows,
            read[2] * buffer_rows,
            read[3] * buffer_rows,
        )
        count_of, rows_of, priority_of, beta_of, gamma_of = read[4], read[5], read[6], read[7], read[8]
        storage = (
            obs + obs_row * row_bytes,
            action.ctypes.data + 4 * action_row,
            reward.ctypes.data + 4 * reward_row,
            flags.ctypes.data + flags_row,
        )
        newest = (count[count_of] - 1) % capacity
        discount_per_step, exponent = gamma[gamma_of], beta[beta_of]
        first_draw = rows_of * batch  # this entry's rows are rows[first_draw : first_draw + batch]
        smallest = np.float32(np.inf)
        for source in range(priority_of * batch, (priority_of + 1) * batch):
            if priority[source] > 0:
                smallest = min(smallest, priority[source])
        for ahead in range(min(LOOKAHEAD, batch)):
            prefetch_window(storage, rows[first_draw + ahead], capacity, num_envs, n_step, row_bytes)
        for draw in range(batch):
            if draw + LOOKAHEAD < batch:
                prefetch_window(storage, rows[first_draw + draw + LOOKAHEAD], capacity, num_envs, n_step, row_bytes)
            out = entry * batch + draw
            p = priority[priority_of * batch + draw]
            weight[out] = (p / smallest) ** -exponent if p > 0 else np.float32(0.0)
            row = min(max(rows[first_draw + draw], 0), buffer_rows - 1)  # clamped, as XLA's gathers clamp
            slot, env = row // num_envs, row % num_envs
            available = (newest - slot) % capacity  # rows written after the start row
            ret, discount, length = np.float32(0.0), np.float32(1.0), 0
            for step in range(min(n_step, available)):
                at = ((slot + step) % capacity) * num_envs + env
                bits = flags[flags_row + at]
                if bits & RESET:
                    break
                ret = ret + discount * reward[reward_row + at]
                length += 1
                discount = discount * discount_per_step * np.float32(0.0 if bits & TERMINATED else 1.0)
                if bits & (TERMINATED | TRUNCATED):
                    break
            a_tm1[out], r_t[out], discount_t[out] = action[action_row + row], ret, discount
            end = ((slot + length) % capacity) * num_envs + env
            numba_ffi.copy_bytes(obs_tm1 + out * row_bytes, storage[0] + row * row_bytes, row_bytes)
            numba_ffi.copy_bytes(obs_t + out * row_bytes, storage[0] + end * row_bytes, row_bytes)
    return numba_ffi.ok()


@njit(inline="always")
def row_valid(flags, first_row, count, capacity, num_envs, history, row):
    """Whether buffer row ``row`` (``slot * E + env``) can start a transition: ``jaxdqn.replay``'s
    ``row_valid`` (written, with a successor, not a RESET row, and with its stack's rows stored)."""
    if not 0 <= row < capacity * num_envs:
        return False
    slot = row // num_envs
    if slot >= min(count, capacity) or ((count - 1) % capacity - slot) % capacity < 1:
        return False
    if flags[first_row + row] & RESET:
        return False
    age = (slot - count) % capacity if count > capacity else slot  # stored rows written before it
    return history == 0 or count <= capacity or age >= history


def refresh_handler(frame):
    """``nodes_out [..., N]`` (aliasing ``nodes``) and ``max_out [...] float32`` from ``nodes
    [..., N] float32``, ``flags [..., C, E] uint8``, ``count [...] int32``, ``index [..., K]
    int32``, ``td [..., K] float32``, ``max_priority``, ``alpha``, ``eps [...] float32``: leaves
    ``index`` get ``(|td| + eps)**alpha`` where that is finite and the row valid, and the max
    follows (both outputs alias their inputs); attribute ``[C, E, frame history, *tree layout]``."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    layout = numba_ffi.attr_i64(frame)
    capacity, num_envs, history, tree = layout[0], layout[1], layout[2], layout[3:]
    nodes, flags, count = numba_ffi.arg_f32(frame, 0), numba_ffi.arg_u8(frame, 1), numba_ffi.arg_i32(frame, 2)
    index, td, max_priority = numba_ffi.arg_i32(frame, 3), numba_ffi.arg_f32(frame, 4), numba_ffi.arg_f32(frame, 5)
    alpha, eps = numba_ffi.arg_f32(frame, 6), numba_ffi.arg_f32(frame, 7)
    out, max_out = numba_ffi.ret_f32(frame, 0), numba_ffi.ret_f32(frame, 1)
    numba_ffi.start_from(out, nodes)
    num_nodes, entries = (
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 0)),
        numba_ffi.last_dim(numba_ffi.arg_dims(frame, 3)),
    )
    leaves, fresh = np.empty(entries, np.int64), np.empty(entries, np.float32)
    touched = np.empty(entries, np.int64)
    for buffer in range(count.size):
        largest, first_row = max_priority[buffer], buffer * capacity * num_envs
        for at in range(buffer * entries, (buffer + 1) * entries):  # start loading the rows' flags and leaves
            row = min(max(index[at], 0), capacity * num_envs - 1)
            numba_ffi.prefetch(flags.ctypes.data + first_row + row)
            numba_ffi.prefetch(out.ctypes.data + 4 * (buffer * num_nodes + row))
        for entry in range(entries):
            at = buffer * entries + entry
            fresh[entry] = priority = (abs(td[at]) + eps[buffer]) ** alpha[buffer]
            valid = row_valid(flags, first_row, count[buffer], capacity, num_envs, history, index[at])
            usable = np.isfinite(priority) and valid
            leaves[entry] = index[at] if usable else -1
            if usable:
                largest = max(largest, priority)
        max_out[buffer] = largest
        sum_tree_kernels.set_in_tree(out, buffer * num_nodes, leaves, fresh, tree[0], tree[1], tree[2:], touched)
    return numba_ffi.ok()


TRANSITIONS = numba_ffi.Target("jaxdqn_replay_transitions", transitions_handler)
REFRESH = numba_ffi.Target("jaxdqn_replay_refresh_priorities", refresh_handler)


def n_step_transitions(obs, action, reward, flags, count, rows, priority, beta, gamma, n_step: int):
    """``(obs_tm1, a_tm1, r_t, discount_t, obs_t, weight)`` of the n-step windows that start at
    buffer rows ``rows [B]`` (``slot * E + env``) of one ring ``obs [C, E, *obs]``, ``action``,
    ``reward``, ``flags [C, E]`` holding ``count`` written steps, drawn with probabilities
    proportional to ``priority [B]`` (``jaxdqn.replay``'s ``window_jnp`` and
    ``importance_weights``)."""
    capacity, num_envs = flags.shape
    fields = {"obs": (obs, obs.dtype), "action": (action, jnp.int32), "reward": (reward, jnp.float32)}
    for name, (array, dtype) in {**fields, "flags": (flags, jnp.uint8)}.items():
        if array.shape[:2] != (capacity, num_envs) or array.dtype != dtype or (name != "obs" and array.ndim != 2):
            raise ValueError(
                f"{name} of shape {array.shape} and dtype {array.dtype} does not fit a ring of flags {flags.shape}: "
                f"need obs [{capacity}, {num_envs}, ...], int32 actions, float32 rewards and uint8 flags "
                f"[{capacity}, {num_envs}]."
            )
    if rows.ndim != 1 or priority.shape != rows.shape:
        raise ValueError(f"rows of shape {rows.shape} and priority of shape {priority.shape} must be one same axis.")
    frames = jax.ShapeDtypeStruct((*rows.shape, *obs.shape[2:]), obs.dtype)
    scalars = jax.ShapeDtypeStruct(rows.shape, jnp.float32)
    shapes = (frames, jax.ShapeDtypeStruct(rows.shape, jnp.int32), scalars, scalars, frames, scalars)
    call = jax.ffi.ffi_call(TRANSITIONS.name, shapes, vmap_method="expand_dims")
    layout = np.array([capacity, num_envs, n_step, np.dtype(obs.dtype).itemsize], np.int64)
    scalars_in = (jnp.asarray(count, jnp.int32), rows.astype(jnp.int32), priority.astype(jnp.float32))
    return call(obs, action, reward, flags, *scalars_in, jnp.float32(beta), jnp.float32(gamma), layout=layout)


def refresh_priorities(tree, flags, count, index, td, max_priority, alpha, eps, history: int):
    """``(nodes, max_priority)`` after leaves ``index [K]`` of the sum tree ``tree`` over the
    ring of ``flags [C, E]`` holding ``count`` steps take ``(|td| + eps)**alpha`` where that is
    finite and the row valid (``jaxdqn.replay``'s ``update_priorities``), updated in place."""
    capacity, num_envs = flags.shape
    if flags.dtype != jnp.uint8 or tree.capacity != capacity * num_envs:
        raise ValueError(
            f"flags of shape {flags.shape} and dtype {flags.dtype} do not fit a tree over {tree.capacity} rows: "
            f"need uint8 flags [C, E] with C * E = {tree.capacity}."
        )
    if index.ndim != 1 or td.shape != index.shape:
        raise ValueError(f"index of shape {index.shape} and td of shape {td.shape} must be the same one axis.")
    layout = sum_tree_kernels.tree_layout(tree.nodes, index, tree.capacity, tree.branching)
    shapes = (jax.ShapeDtypeStruct(tree.nodes.shape, jnp.float32), jax.ShapeDtypeStruct((), jnp.float32))
    call = jax.ffi.ffi_call(REFRESH.name, shapes, vmap_method="broadcast_all", input_output_aliases={0: 0, 5: 1})
    operands = (tree.nodes, flags, jnp.asarray(count, jnp.int32), index.astype(jnp.int32), td.astype(jnp.float32))
    scalars = [jnp.asarray(value, jnp.float32) for value in (max_priority, alpha, eps)]
    return call(*operands, *scalars, layout=np.array([capacity, num_envs, history, *layout], np.int64))
