"""Training speed on CartPole-v1 with the ``cartpole`` preset's hyperparameters, against peers.

``--presets cartpole c51 rainbow`` also times other presets on CartPole-v1 (their own
hyperparameters, the env switched to CartPole), each beside the others in the same invocation.

jaxdqn runs S seeds in one process (``--seeds``, default 1 4 16 64); Stable-Baselines3's DQN (and
SBX's, when installed) run one seed with the same hyperparameters. Every run is the full training
loop for ``--steps`` env steps per seed, learning included, timed end to end (jit compilation
included), each in a fresh subprocess so its peak memory (max RSS) is its own.

jaxdqn compiles its programs afresh by default (``--cache cold``), as a first run does;
``--cache warm`` measures a repeated run instead: an untimed run of the same S first fills a
compilation cache (the one ``jaxdqn train`` keeps, ``jaxdqn.cli.use_compilation_cache``) in a
temporary folder, and the timed run reads it. ``--cache cold warm`` measures both.

    pip install torch==2.13.0 -e ".[bench]"   # CPU torch for the SB3 peer
    python benchmarks/sps.py [--steps 100000] [--seeds 1 4 16 64] [--peers sb3 sbx] [--cache cold warm]
        [--presets cartpole c51 rainbow]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

PEER_KWARGS = dict(  # CleanRL's dqn_jax.py CartPole settings in SB3's names
    learning_rate=2.5e-4,
    buffer_size=10_000,
    learning_starts=10_000,
    batch_size=128,
    gamma=0.99,
    train_freq=10,
    gradient_steps=1,
    target_update_interval=500,
    exploration_fraction=0.5,
    exploration_initial_eps=1.0,
    exploration_final_eps=0.05,
    policy_kwargs=dict(net_arch=[120, 84]),
)


def run_jaxdqn(num_seeds: int, steps: int, preset_name: str = "cartpole") -> dict:
    from jaxdqn.cli import use_compilation_cache, use_two_cpu_devices

    use_two_cpu_devices()  # as `jaxdqn train` does: the learner gets its own CPU device
    use_compilation_cache()  # off unless measure() names a folder (--cache warm)
    from jaxdqn.host.training import train
    from jaxdqn.presets import get_preset

    preset = get_preset(preset_name)
    loop = dataclasses.replace(preset.loop, eval_every=0, eval_episodes=1, log_every=steps)
    cfg = dataclasses.replace(preset, env_id="CartPole-v1", num_seeds=num_seeds, total_steps=steps, loop=loop)
    start = time.perf_counter()
    train(cfg, progress=False)
    wall = time.perf_counter() - start
    return {"wall_s": wall, "sps": num_seeds * steps / wall}


def run_peer(name: str, steps: int) -> dict:
    import gymnasium as gym

    if name == "sb3":
        from stable_baselines3 import DQN
    else:
        from sbx import DQN
    env = gym.make("CartPole-v1")
    kwargs = dict(PEER_KWARGS)
    if name == "sb3":
        kwargs["max_grad_norm"] = 1e9  # CleanRL does not clip; SB3 clips at 10 by default
    model = DQN("MlpPolicy", env, seed=1, verbose=0, **kwargs)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    return {"wall_s": wall, "sps": steps / wall}


def one(kind: str, num_seeds: int, steps: int) -> None:
    """``kind``: ``jaxdqn:PRESET``, ``sb3`` or ``sbx``."""
    result = run_jaxdqn(num_seeds, steps, kind.split(":")[1]) if kind.startswith("jaxdqn") else run_peer(kind, steps)
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def measure(kind: str, num_seeds: int, steps: int, cache: str = "off") -> dict | None:
    """One run in a fresh process; ``cache``: jaxdqn's compilation cache folder, or ``off``."""
    cmd = [sys.executable, __file__, "--one", kind, "--seeds", str(num_seeds), "--steps", str(steps)]
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "JAXDQN_COMPILATION_CACHE": cache})
    if done.returncode != 0:
        print(f"{kind} failed:\n{done.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--peers", nargs="*", default=["sb3", "sbx"])
    parser.add_argument("--cache", nargs="+", choices=["cold", "warm"], default=["cold"])
    parser.add_argument("--presets", nargs="+", default=["cartpole"])
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        return one(args.one, args.seeds[0], args.steps)

    print(
        f"# CartPole-v1, presets {', '.join(args.presets)}, {args.steps} env steps per seed; {platform.machine()}, "
        f"{platform.processor() or platform.platform()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}"
    )
    peers = {}
    for peer in args.peers:
        result = measure(peer, 1, args.steps)
        if result:
            peers[peer] = result
    base = peers.get("sb3", {}).get("sps")
    print("| run | seeds | wall (s) | SPS (all seeds) | SPS per seed | x SB3 | peak RSS (MiB) |")
    print("|---|---|---|---|---|---|---|")

    def row(name, seeds, r):
        ratio = f"{r['sps'] / base:.2f}" if base else "-"
        print(
            f"| {name} | {seeds} | {r['wall_s']:.1f} | {r['sps']:,.0f} | {r['sps'] / seeds:,.0f} | {ratio} "
            f"| {r['peak_rss_mib']:,.0f} |",
            flush=True,
        )

    for peer, r in peers.items():
        row({"sb3": "Stable-Baselines3 DQN", "sbx": "SBX DQN"}[peer], 1, r)
    with tempfile.TemporaryDirectory() as folder:
        for num_seeds in args.seeds:
            for mode in args.cache:
                for preset in args.presets:
                    kind = f"jaxdqn:{preset}"
                    cache = "off" if mode == "cold" else folder
                    if mode == "warm":
                        measure(kind, num_seeds, args.steps, cache)  # compiles into the cache, untimed
                    result = measure(kind, num_seeds, args.steps, cache)
                    if result:
                        name = "jaxdqn" if preset == "cartpole" else f"jaxdqn {preset}"
                        row(f"{name} ({mode} cache)", num_seeds, result)


if __name__ == "__main__":
    main()
