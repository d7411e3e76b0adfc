"""Cost of one CartPole vector step: jaxdqn's per-env-seeded numpy CartPole against gymnasium's.

``jaxdqn.host.vector_cartpole.SeededCartPoleVectorEnv`` keeps gymnasium's ``CartPoleVectorEnv``
physics and gives every env its own generator (so a seed's episodes do not depend on the envs
beside it); this measures what that costs per ``step`` call, and what ``SyncVectorEnv`` of
``gym.make`` envs (the other way to seed envs one by one) would cost instead. Random actions,
episodes ending and resetting as in a run; the three are timed in alternating rounds, and each
row is the median over rounds.

    python benchmarks/vector_envs.py [--envs 4 16 64] [--steps 20000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from jaxdqn.host.vector_cartpole import make as seeded_cartpole


def builders(num_envs: int) -> dict:
    vectorised = {"num_envs": num_envs, "vectorization_mode": "vector_entry_point"}
    return {
        "jaxdqn seeded numpy": lambda: seeded_cartpole("CartPole-v1", num_envs),
        "gymnasium numpy": lambda: gym.make_vec("CartPole-v1", **vectorised),
        "gymnasium SyncVectorEnv": lambda: gym.vector.SyncVectorEnv(
            [lambda: gym.make("CartPole-v1") for _ in range(num_envs)], autoreset_mode=AutoresetMode.NEXT_STEP
        ),
    }


def step_us(env, num_envs: int, steps: int, seed: int) -> float:
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 2, (steps, num_envs))
    for a in actions[: steps // 10]:  # warm up
        env.step(a)
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    return (time.perf_counter() - start) / steps * 1e6


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", type=int, nargs="+", default=[4, 16, 64])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}")
    print("| envs | jaxdqn seeded numpy (us/step) | gymnasium numpy | ratio | gymnasium SyncVectorEnv | ratio |")
    print("|---|---|---|---|---|---|")
    for num_envs in args.envs:
        made = {name: build() for name, build in builders(num_envs).items()}
        times: dict[str, list[float]] = {name: [] for name in made}
        for round_ in range(args.rounds):
            for name, env in made.items():
                times[name].append(step_us(env, num_envs, args.steps, seed=round_))
        ours, numpy_, sync = (statistics.median(times[name]) for name in made)
        print(f"| {num_envs} | {ours:.1f} | {numpy_:.1f} | {ours / numpy_:.2f}x | {sync:.1f} | {ours / sync:.2f}x |")
        for env in made.values():
            env.close()


if __name__ == "__main__":
    main()
