"""What a checkpoint costs: save (the part that blocks the training loop, and until complete),
restore, and size on disk, for the whole state of 8 seeds of ``cartpole-per`` at two replay
capacities. The replay is filled with random rows first, so compression does not flatter the
sizes.

    python benchmarks/checkpoint.py [--capacities 10000 1000000] [--seeds 8]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxdqn.builder import build_core
from jaxdqn.core import seed_keys
from jaxdqn.host.checkpoint import RunCheckpoints
from jaxdqn.host.loop import LoopState
from jaxdqn.presets import get_preset


def filled_state(capacity: int, seeds: int):
    cfg = get_preset("cartpole-per")
    cfg = dataclasses.replace(cfg, num_seeds=seeds, replay=dataclasses.replace(cfg.replay, capacity=capacity))
    core = build_core(cfg, num_actions=2)
    state = core.init(seed_keys(0, seeds), np.zeros(4, np.float32))
    rng = np.random.default_rng(0)
    replay = state.replay._replace(
        obs=jax.device_put(rng.normal(size=state.replay.obs.shape).astype(np.float32), state.replay.obs.sharding),
        info=jax.device_put(rng.normal(size=state.replay.info.shape).astype(np.float32), state.replay.obs.sharding),
    )
    loop = LoopState.begin(np.zeros((seeds, cfg.num_envs, 4), np.float32))
    return state._replace(replay=replay), loop


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--capacities", type=int, nargs="+", default=[10_000, 1_000_000])
    parser.add_argument("--seeds", type=int, default=8)
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, jax {jax.__version__}")
    print("| replay rows per seed | seeds | save, blocking (ms) | save, complete (ms) | restore (ms) | on disk (MB) |")
    print("|---|---|---|---|---|---|")
    for capacity in args.capacities:
        state, loop = filled_state(capacity, args.seeds)
        folder = Path(tempfile.mkdtemp())
        checkpoints = RunCheckpoints(folder, keep=2)
        blocking, complete = [], []
        for step in range(1, 4):
            start = time.perf_counter()
            checkpoints.save(step, state, loop, {"envs": None}, {})
            blocking.append(time.perf_counter() - start)
            checkpoints.manager.wait_until_finished()
            complete.append(time.perf_counter() - start)
        start = time.perf_counter()
        jax.block_until_ready(checkpoints.restore(state).state)
        restore = time.perf_counter() - start
        checkpoints.close()
        size = sum(p.stat().st_size for p in (folder / "checkpoints" / "3").rglob("*") if p.is_file())
        shutil.rmtree(folder)
        print(
            f"| {capacity:,} | {args.seeds} | {1e3 * min(blocking):.0f} | {1e3 * min(complete):.0f} | "
            f"{1e3 * restore:.0f} | {size / 2**20:.1f} |"
        )


if __name__ == "__main__":
    jax.config.update("jax_num_cpu_devices", 2)
    main()
