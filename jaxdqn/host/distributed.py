"""Multi-host runs: one jaxdqn process per host, joined by ``jax.distributed`` (host side).

Every process runs a contiguous block of the seeds (with every setting of a sweep) on its own
local devices and envs, so the member axis is split across processes as it is sharded across
the devices of one process. Members never communicate, so training needs no global arrays:
JAX's multi-controller runtime gives each process its identity, and global arrays appear only
in checkpoints and the final gather. Each process writes its part of the run into
``OUT/process-P/`` (config and metrics, with global seed indices); at the end process 0
gathers the final eval returns and throughput (``multihost_utils.process_allgather``) and
writes ``OUT/summary.json`` (plus ``sweep.csv``) and ``OUT/metrics.jsonl``, all rows merged.

Seed ``i`` gets the key of seed ``i`` and its envs the seeds they have in a one-process run,
so a multi-process run repeats the one-process run seed for seed, with one exception: a
numpy-vectorised env (CartPole with 4+ envs per process) draws all its envs from one
generator, so its episodes then depend on the split.

Checkpoints are one orbax checkpoint of the whole run in ``OUT/checkpoints/``, written by all
processes together: every state leaf with a member axis becomes, for the save, a global array
whose member axis spans the processes (``global_members``; each process writes its own block),
and the per-process meta (env state, metrics offset, wall time) is gathered into one JSON list.
A multi-host run is resumed by the same launch with ``--resume OUT``, and ``jaxdqn eval OUT``
reads all seeds in one process.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxdqn.config import require, require_int


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join the run's ``num_processes`` processes (``coordinator``: ``HOST:PORT`` of process 0)
    before any JAX computation; ``ValueError`` names a bad argument."""
    host, _, port = coordinator.rpartition(":")
    require(bool(host) and port.isdigit(), "coordinator", coordinator, "use HOST:PORT of process 0")
    require_int("num_processes", num_processes, 1)
    require_int("process_id", process_id, 0)
    require(process_id < num_processes, "process_id", process_id, f"must be below num_processes={num_processes}")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def seed_block(num_seeds: int) -> tuple[int, int]:
    """``(first, count)``: the seeds ``first .. first + count - 1`` that this process runs."""
    processes = jax.process_count()
    if num_seeds % processes:
        raise ValueError(
            f"num_seeds={num_seeds} cannot be split evenly over {processes} processes; "
            f"use a multiple of {processes} seeds."
        )
    count = num_seeds // processes
    return jax.process_index() * count, count


def process_dir(out: Path) -> Path:
    """This process's part of the run folder ``out``: ``out`` itself in a one-process run."""
    return out / f"process-{jax.process_index()}" if is_multi_process() else out


def is_multi_process() -> bool:
    """Whether this process is one of several joined by ``initialize``."""
    return jax.process_count() > 1


def is_main() -> bool:
    """Whether this process writes the run's merged outputs (process 0)."""
    return jax.process_index() == 0


def gather(values) -> np.ndarray:
    """``[P, ...]``: ``values`` (same shape in every process) of all processes, in order."""
    local = np.asarray(values)
    if not is_multi_process():
        return local[None]
    return np.asarray(multihost_utils.process_allgather(local))


def setting_major(per_process: np.ndarray, groups: int) -> np.ndarray:
    """``[P, K * S_p, ...]`` values of each process's members (setting-major within a process)
    -> ``[K * S, ...]`` in the run's member order (setting-major over all ``S = P * S_p`` seeds)."""
    processes, rest = per_process.shape[0], per_process.shape[2:]
    return per_process.reshape(processes, groups, -1, *rest).swapaxes(0, 1).reshape(-1, *rest)


def merge_metrics(out: Path) -> None:
    """``out/metrics.jsonl``: the rows of every process's ``metrics.jsonl``, process by process."""
    parts = sorted(out.glob("process-*/metrics.jsonl"), key=lambda p: int(p.parent.name.split("-")[1]))
    with open(out / "metrics.jsonl", "w", encoding="utf-8") as merged:
        for part in parts:
            merged.write(part.read_text(encoding="utf-8"))


def gather_json(value) -> list:
    """``[P]``: the JSON-able ``value`` of every process, in process order."""
    data = np.frombuffer(json.dumps(value).encode(), np.uint8)
    lengths = gather([len(data)])[:, 0]
    padded = np.zeros(int(lengths.max()), np.uint8)
    padded[: len(data)] = data
    return [json.loads(bytes(row[:n])) for row, n in zip(gather(padded), lengths)]


def member_sharding() -> NamedSharding:
    """The member axis over one device of each process, in process order."""
    devices = [jax.local_devices(process_index=p)[0] for p in range(jax.process_count())]
    return NamedSharding(Mesh(np.array(devices), ("processes",)), PartitionSpec("processes"))


def global_members(value: np.ndarray):
    """A global array of this process's block ``value [M, ...]`` of members, the blocks of all
    processes one after the other (``[P * M, ...]``); 0-d values (counters alike in every
    process) stay as they are."""
    if value.ndim == 0:
        return value
    return jax.make_array_from_process_local_data(
        member_sharding(), value, (value.shape[0] * jax.process_count(), *value.shape[1:])
    )


def local_members(value) -> np.ndarray:
    """This process's block of a ``global_members`` array (numpy leaves as they are)."""
    return np.array(value.addressable_data(0) if isinstance(value, jax.Array) else value)  # writable
