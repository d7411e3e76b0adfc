"""Prioritised replay operations: jaxdqn against flashbax's prioritised flat buffer, same run.

At capacities 2**16 and 2**20 rows (obs of 8 float32, 16 envs adding one row each per add,
1-step transitions): ``add`` of 16 rows, ``sample`` of 256 transitions (with importance weights;
a new key each call), and a priority update of 256 rows (those a sample drew; other rows each
call), each jitted on its own (state donated where it is replaced) and timed as the best of 7
rounds of back-to-back calls (each after untimed calls of its own, ``round_us``), after a
warm-up round, with the rounds of the two libraries alternating (this VM's speed drifts by up to
2x over minutes, so measuring one library after the other skews the ratio). Two more rows:
``update, then sample`` in one program (as ``train_step`` runs them: the previous batch's
priorities refreshed, then the next batch drawn), and the ``floor``, a call that only passes the
donated state through (what every separate call costs before its own work). jaxdqn's ``add``
leaves the tree alone and its ``sync`` gives the new rows their priorities once per update, so
the table also shows ``add + sync`` per 16 rows. The ratio column is flashbax time / jaxdqn
time.

A second table splits jaxdqn's separate ``sample`` and ``update`` calls: each against the same
compiled program whose CPU kernel does no work (same operands and results), so the difference is
the kernel's work and the rest is what the call itself costs (JAX's dispatch, the outputs).

    pip install -e ".[bench]"
    python benchmarks/replay.py [--calls 300]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import itertools
import platform
import time
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn.kernels import numba_ffi
from jaxdqn.kernels import replay as replay_kernels
from jaxdqn.replay import make_replay

ENVS, BATCH, OBS = 16, 256, 8


def round_us(step, calls: int) -> float:
    """Mean time per call of ``calls`` back-to-back calls, after ``calls // 4`` (at least one)
    untimed ones; ``step()`` runs one call and returns a value to wait for. The untimed calls
    are there because the rounds alternate between the libraries: jaxdqn's first 30 calls of 2^20
    samples after a flashbax round ran 1.6x slower than its steady state (80.6 against ~52 us,
    medians of 8 rounds; the next 30, 1.1x), the other library's work having evicted this one's
    caches, while flashbax's first calls ran as its later ones; a round of 300 timed calls would
    carry ~3 us per call of that switch."""
    for _ in range(max(1, calls // 4)):
        out = step()
    jax.block_until_ready(out)
    start = time.perf_counter()
    for _ in range(calls):
        out = step()
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / calls * 1e6


def best_pair_us(ours, theirs, calls: int, rounds: int = 7) -> tuple[float, float]:
    """Best time per call of each of two steps over ``rounds`` rounds that alternate between
    them (so a slow spell of this shared VM hits both), after one warm-up round each (the first
    rounds here run up to 1.5x slower)."""
    round_us(ours, calls), round_us(theirs, calls)
    times = [(round_us(ours, calls), round_us(theirs, calls)) for _ in range(rounds)]
    return min(t for t, _ in times), min(t for _, t in times)


def floor_step(holder: dict, touch):
    """A call that takes the buffer state donated and returns it with one scalar changed: the
    fixed cost of any jitted operation on the whole state, before its own work."""
    touch_jit = jax.jit(touch, donate_argnums=0)

    def step():
        holder["state"] = touch_jit(holder["state"])
        return holder["state"]

    return step


LOOPED = "update, then sample, in a jitted loop (per iteration)"
LOOP_ITERATIONS = 100


def looped_step(holder: dict, iteration, index, batch):
    """A call that runs ``LOOP_ITERATIONS`` iterations of ``iteration(state, index, batch, key) ->
    (state, next index, next batch)`` in one ``fori_loop`` (a new key each, folded in), as a
    training program runs them: the cost of the work itself, without a call's dispatch; the time
    is per iteration. The batches are carried out of the loop, so XLA keeps all of their work
    (it drops what no output uses: with only the indices carried, the observations and returns
    were never gathered)."""

    @functools.partial(jax.jit, donate_argnums=0)
    def loop(state, index, batch, key):
        def body(i, carry):
            return iteration(*carry, jax.random.fold_in(key, i))

        return jax.lax.fori_loop(0, LOOP_ITERATIONS, body, (state, index, batch))

    keys = itertools.cycle(jax.random.split(jax.random.key(2), 16))
    carry = {"index": index, "batch": batch}

    def step():
        holder["state"], carry["index"], carry["batch"] = loop(
            holder["state"], carry["index"], carry["batch"], next(keys)
        )
        return carry["index"]

    return step


def sample_and_update_steps(holder: dict, sample, update, index_of, calls: int) -> dict:
    """The steps of the rows ``sample``, ``update``, ``update, then sample (one program)`` and
    ``LOOPED`` for one library, from its ``sample(state, key) -> batch``, ``update(state, rows)
    -> state`` and ``index_of(batch) -> rows``; the state lives in ``holder``."""
    sample_jit, update_jit = jax.jit(sample), jax.jit(update, donate_argnums=0)
    keys, indices = fresh_draws(lambda key: index_of(sample_jit(holder["state"], key)), calls)

    def update_then_sample(state, index, key):
        state = update(state, index)
        return state, sample(state, key)

    fused = jax.jit(update_then_sample, donate_argnums=0)

    def update_step():
        holder["state"] = update_jit(holder["state"], next(indices))
        return holder["state"]

    def fused_step():
        holder["state"], drawn = fused(holder["state"], next(indices), next(keys))
        return index_of(drawn)

    def iteration(state, index, previous, key):
        state, drawn = update_then_sample(state, index, key)
        return state, index_of(drawn), drawn

    return {
        "sample": lambda: sample_jit(holder["state"], next(keys)),
        "update": update_step,
        "update, then sample (one program)": fused_step,
        LOOPED: looped_step(holder, iteration, next(indices), sample_jit(holder["state"], next(keys))),
    }


def fresh_draws(sample_indices, count: int):
    """Endless iterators over ``count`` keys and over the rows each key samples
    (``sample_indices(key)``): every call of a round draws or updates rows of its own, as
    training does, instead of the rows a repeated key keeps in the caches."""
    keys = list(jax.random.split(jax.random.key(1), count))
    return itertools.cycle(keys), itertools.cycle([sample_indices(key) for key in keys])


def filled_jaxdqn(capacity: int):
    """``(replay, state, add)``: jaxdqn's prioritised replay of ``capacity`` rows, half full and
    synced, and its jitted ``add`` (state donated) of the benchmark's 16 rows."""
    replay = make_replay(capacity=capacity // ENVS, num_envs=ENVS, prioritized=True, sync_every=1)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(ENVS, OBS)), jnp.float32)
    action, reward, no = jnp.zeros(ENVS, jnp.int32), jnp.ones(ENVS), jnp.zeros(ENVS, bool)
    add_jit = jax.jit(replay.add, donate_argnums=0)

    def add(state):
        return add_jit(state, obs, action, reward, no, no, no)

    state = replay.init(np.zeros(OBS, np.float32))
    for _ in range(capacity // ENVS // 2):  # half full
        state = add(state)
    return replay, jax.jit(lambda s: replay.sync(s, whole=True))(state), add


def jaxdqn_operations(replay):
    """jaxdqn's ``sample(state, key)`` and ``update(state, rows)`` as the benchmark calls them."""
    td = jnp.asarray(np.random.default_rng(1).normal(size=BATCH), jnp.float32)
    return (
        lambda state, key: replay.sample(state, key, BATCH, 0.5),
        lambda state, index: replay.update_priorities(state, index, td),
    )


def jaxdqn_steps(capacity: int, calls: int) -> dict:
    replay, state, add = filled_jaxdqn(capacity)
    sync = jax.jit(lambda s: replay.sync(s, whole=False), donate_argnums=0)
    holder = {"state": state}

    def add_step():
        holder["state"] = add(holder["state"])
        return holder["state"].cursor

    def add_sync_step():
        holder["state"] = sync(add(holder["state"]))
        return holder["state"].cursor

    sample, update = jaxdqn_operations(replay)
    operations = sample_and_update_steps(
        holder, sample=sample, update=update, index_of=lambda batch: batch.index, calls=calls
    )
    return {
        "floor": floor_step(holder, lambda s: s._replace(cursor=s.cursor.at[0].add(1))),
        "add": add_step,
        "add + sync": add_sync_step,
        **operations,
    }


def skip_work(frame):
    """A CPU kernel that does no work (it only answers XLA's metadata query)."""
    if numba_ffi.answer_metadata(frame):
        return numba_ffi.ok()
    return numba_ffi.ok()


NO_WORK = numba_ffi.Target("jaxdqn_benchmark_no_work", skip_work)


def compiled(function, *args, donate: bool = False, work: bool = True):
    """``function`` compiled for ``args`` (state first, donated with ``donate``), an executable
    held outside JAX's caches; with ``work=False`` traced with jaxdqn's sample and refresh kernels
    replaced by ``NO_WORK``: the same program, operands and results, so its time is what the
    call costs besides the kernel's work. JAX caches the branches of ``platform_dependent`` by
    callable, so each compilation starts from cleared caches."""
    jax.clear_caches()
    kernels = {"PRIORITIZED_SAMPLE": NO_WORK, "REFRESH": NO_WORK} if not work else {}
    with mock.patch.multiple(replay_kernels, **kernels) if kernels else contextlib.nullcontext():
        executable = jax.jit(function, donate_argnums=0 if donate else ()).lower(*args).compile()
    jax.clear_caches()
    return executable


def kernel_shares(capacity: int, calls: int) -> dict:
    """``{operation: (whole call, the same call whose kernel does no work)}`` for jaxdqn's
    ``sample`` and ``update`` at ``capacity`` rows, timed alternating (``best_pair_us``)."""
    replay, state, _ = filled_jaxdqn(capacity)
    sample, update = jaxdqn_operations(replay)
    holder, sample_jit = {"state": state}, jax.jit(sample)
    keys, indices = fresh_draws(lambda key: sample_jit(holder["state"], key).index, calls)
    example_key, example_index = jax.random.key(0), jnp.zeros(BATCH, jnp.int32)
    steps = {}
    for work in (True, False):
        sample_call = compiled(sample, state, example_key, work=work)
        update_call = compiled(update, state, example_index, donate=True, work=work)

        def update_step(update_call=update_call):
            holder["state"] = update_call(holder["state"], next(indices))
            return holder["state"]

        steps[work] = {"sample": lambda call=sample_call: call(holder["state"], next(keys)), "update": update_step}
    return {op: best_pair_us(steps[True][op], steps[False][op], calls) for op in ("sample", "update")}


def flashbax_steps(capacity: int, calls: int) -> dict:
    import flashbax

    buffer = flashbax.make_prioritised_flat_buffer(
        max_length=capacity, min_length=BATCH, sample_batch_size=BATCH, add_batch_size=ENVS, priority_exponent=0.6
    )
    rng = np.random.default_rng(0)
    row = {"obs": jnp.zeros(OBS), "action": jnp.int32(0), "reward": jnp.float32(0)}
    rows = {
        "obs": jnp.asarray(rng.normal(size=(ENVS, OBS)), jnp.float32),
        "action": jnp.zeros(ENVS, jnp.int32),
        "reward": jnp.ones(ENVS),
    }
    add = jax.jit(buffer.add, donate_argnums=0)
    state = buffer.init(row)
    for _ in range(capacity // ENVS // 2):
        state = add(state, rows)
    holder = {"state": state}

    def add_step():
        holder["state"] = add(holder["state"], rows)
        return holder["state"].current_index

    priorities = jnp.asarray(np.abs(rng.normal(size=BATCH)) + 1e-6, jnp.float32)
    operations = sample_and_update_steps(
        holder,
        sample=buffer.sample,
        update=lambda state, indices: buffer.set_priorities(state, indices, priorities),
        index_of=lambda batch: batch.indices,
        calls=calls,
    )
    return {
        "floor": floor_step(holder, lambda s: s.replace(current_index=s.current_index + 1)),
        "add": add_step,
        "add + sync": add_step,  # flashbax's add sets the priorities itself
        **operations,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=300)
    args = parser.parse_args()
    print(
        f"machine: {platform.machine()}, {jax.device_count()} x {jax.devices()[0].device_kind}, jax {jax.__version__}"
    )
    print("| capacity | operation | jaxdqn (us) | flashbax (us) | flashbax / jaxdqn |")
    print("|---|---|---|---|---|")
    for exponent in (16, 20):
        ours, theirs = jaxdqn_steps(2**exponent, args.calls), flashbax_steps(2**exponent, args.calls)
        times = {op: best_pair_us(ours[op], theirs[op], args.calls) for op in ours if op != LOOPED}
        looped = best_pair_us(ours[LOOPED], theirs[LOOPED], max(args.calls // LOOP_ITERATIONS, 3))
        times[LOOPED] = tuple(t / LOOP_ITERATIONS for t in looped)
        times["sample + update"] = tuple(a + b for a, b in zip(times["sample"], times["update"]))
        operations = ("floor", "add", "add + sync", "sample", "update", "sample + update")
        for op in (*operations, "update, then sample (one program)", LOOPED):
            mine, peer = times[op]
            print(f"| 2^{exponent} | {op} | {mine:.1f} | {peer:.1f} | {peer / mine:.2f}x |", flush=True)
    print("\njaxdqn's separate calls: the whole call against the same call whose kernel does no work")
    print("| capacity | operation | whole call (us) | kernel doing no work (us) | the kernel's work (us) |")
    print("|---|---|---|---|---|")
    for exponent in (16, 20):
        for op, (whole, idle) in kernel_shares(2**exponent, args.calls).items():
            print(f"| 2^{exponent} | {op} | {whole:.1f} | {idle:.1f} | {whole - idle:.1f} |", flush=True)


if __name__ == "__main__":
    main()
