"""Per-call cost of the step cycle's entry points on a preset's env shapes (default ``cartpole``).

Prints, for S seeds: acting with its actions in hand, as the loop does where some env acts
greedily: the Q-values on the host in numpy (MLP networks, ``HostQ``) or from the jitted
``q_values`` on device, and the actor's choice (``Core.actor.choose``); ``train_step`` (the
staged rows of one training period written, a batch sampled, one update) waited for; and two
peers measured in the same run:

- the floor of this machine: a trivial jitted call whose result is fetched (``x floor``);
- the bare update: the preset's own network, loss and optimiser (``jaxdqn.agent``) on a fixed
  batch of the replay's dtypes, S members vmapped in one jitted call with the state donated, no
  replay (``bare us`` per member-update), the target synced as ``learn`` syncs it (under the
  member axis). Both it and ``train_step`` run as the loop runs them
  between log rows, without the gradient norm (``log_metrics=False``). ``x bare`` is
  ``train_step`` per seed over the bare update per member times ``gradient_steps``: what the
  step cycle costs beyond the update. The two take turns in 20 rounds (``alternated_us``), each
  round's calls back to back: each time is the median over the rounds, and ``x bare`` is the
  median of the rounds' ratios, with their quartiles (``x bare q1-q3``) to show the spread.

With ``--torch`` (CNN presets), also PyTorch's update of the same network on 2 threads, and
``x torch``: ``train_step`` per seed over it. The observations are real ones from the preset's env.

    python benchmarks/step_costs.py [--preset cartpole] [--seeds 1 8 16] [--calls 2000] [--torch]
"""

from __future__ import annotations

import argparse
import functools
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxdqn.builder import agent_from, build_core, network_from
from jaxdqn.core import MEMBER_AXIS, seed_keys
from jaxdqn.host.envs import HostEnvs
from jaxdqn.host.loop import RowStage
from jaxdqn.presets import get_preset
from jaxdqn.types import Batch


def per_call_us(fn, calls: int) -> float:
    fn()  # compile / warm up
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def alternated_us(fns, calls: int, rounds: int = 20) -> np.ndarray:
    """Each of ``fns``' cost per call (us) in each of ``rounds`` rounds of ``calls // rounds``
    calls, ``[len(fns), rounds]``. The functions take turns round by round, so that a drift of
    the machine's speed (this VM's moves by up to 2x within a second) moves all of them alike:
    a ratio is read round by round and its median taken, never a ratio of far-apart runs."""
    times = np.empty((len(fns), rounds))
    for turn in range(rounds):
        for index, fn in enumerate(fns):
            times[index, turn] = per_call_us(fn, max(1, calls // rounds))
    return times


def step_calls(cfg, num_seeds: int):
    """``host_act()`` (``None`` for networks that act on device), ``device_act()`` and
    ``train()``, sharing one training state whose replay holds rows to sample."""
    envs = HostEnvs(cfg.env_id, num_seeds, 1, seed=0)
    obs = envs.reset()
    core = build_core(cfg, envs.num_actions, num_seeds, envs.obs_shape, envs.frame_stack)
    holder = {"state": core.init(seed_keys(0, num_seeds), np.zeros(envs.obs_shape, envs.obs_dtype))}
    holder["state"], noise, scheduled, network_noise = core.exploration(holder["state"], 0)
    plan = core.actor.prepare(np.asarray(noise), np.asarray(scheduled), envs.num_actions, np)
    step_noise = None if network_noise is None else np.asarray(network_noise)[:, 0]  # a noisy network's, [S, E, D]
    period = cfg.loop.train_freq
    stage = RowStage(num_seeds, period, 1, envs.obs_shape, envs.obs_dtype)
    actions, zeros = np.zeros((num_seeds, 1), np.int32), np.zeros((num_seeds, 1), bool)
    for _ in range(period):
        stage.put(obs, actions, zeros.astype(np.float32), zeros, zeros, zeros)
    staged = stage.take()
    for _ in range(max(1, 200 // period)):  # rows to sample from
        holder["state"] = core.add_rows(holder["state"], *staged)
    envs.close()

    def bare_update():
        holder["agent"], _, metrics = bare(holder["agent"], batch, weights)
        jax.block_until_ready(metrics)

    agent = agent_from(cfg, network_from(cfg, envs.num_actions, envs.obs_shape))
    initial = jax.vmap(agent.init, in_axes=(0, None))(seed_keys(1, num_seeds), np.zeros(envs.obs_shape, np.float32))
    holder["agent"] = jax.tree.map(jnp.copy, initial)  # the target starts as the params' own buffer
    batch = bare_batch(cfg, num_seeds, envs.obs_shape, envs.obs_dtype, envs.num_actions)
    weights = np.ones((num_seeds, cfg.replay.batch_size), np.float32)
    update = functools.partial(agent.update, log_metrics=False, member_axis=MEMBER_AXIS)
    bare = jax.jit(jax.vmap(update, axis_name=MEMBER_AXIS), donate_argnums=0)

    def device_act():
        core.actor.choose(plan, 0, np.asarray(core.q_values(holder["state"].acting_params, obs, step_noise)), np)

    def train():
        holder["state"], metrics = core.train_step(holder["state"], *staged, 0, False)
        jax.block_until_ready(metrics)

    if core.host_q is None:
        return None, device_act, train, bare_update
    host_q = core.host_q(np.zeros(envs.obs_shape, envs.obs_dtype))
    host_q.bind(holder["state"].acting_params)

    def host_act():
        core.actor.choose(plan, 0, host_q(obs, step_noise), np)

    return host_act, device_act, train, bare_update


def bare_batch(cfg, num_seeds: int, obs_shape, obs_dtype, num_actions: int) -> Batch:
    """A fixed batch ``[S, B, ...]`` of the replay's dtypes (frames as the env gives them: the
    network casts them), random values."""
    rng = np.random.default_rng(0)
    size = (num_seeds, cfg.replay.batch_size)

    def obs():
        values = rng.random((*size, *obs_shape))
        return (values < 0.1 if obs_dtype == np.bool_ else values * (255 if obs_dtype == np.uint8 else 1)).astype(
            obs_dtype
        )

    return Batch(
        obs_tm1=obs(),
        a_tm1=rng.integers(0, num_actions, size).astype(np.int32),
        r_t=rng.random(size).astype(np.float32),
        discount_t=np.full(size, cfg.replay.gamma, np.float32),
        obs_t=obs(),
        index=np.zeros(size, np.int32),
        weight=np.ones(size, np.float32),
    )


def torch_update_us(obs_shape, num_actions: int, batch_size: int, calls: int, threads: int = 2) -> float | None:
    """Microseconds per update of the same CNN DQN in PyTorch (``threads`` threads): the MinAtar
    paper's network for small grids, the Nature DQN's for frames; batch ``batch_size``, Huber loss
    against a target network, centred RMSProp; ``None`` where torch is not installed."""
    try:
        import torch
        from torch import nn
    except ImportError:
        return None
    torch.set_num_threads(threads)
    height, _, channels = obs_shape

    def network():
        if height < 36:  # the MinAtar CNN (jaxdqn.agent.networks.MinAtarCNN)
            torso = [nn.Conv2d(channels, 16, 3), nn.ReLU(), nn.Flatten(), nn.Linear(16 * (height - 2) ** 2, 128)]
        else:  # the Nature CNN (jaxdqn.agent.networks.NatureCNN)
            torso = [nn.Conv2d(channels, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU()]
            torso += [nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(3136, 512)]
        return nn.Sequential(*torso, nn.ReLU(), nn.Linear(torso[-1].out_features, num_actions))

    online, target = network(), network()
    optimizer = torch.optim.RMSprop(online.parameters(), lr=2.5e-4, alpha=0.95, eps=0.01, centered=True)
    obs, next_obs = (torch.rand(batch_size, channels, height, height) for _ in range(2))
    actions, rewards = torch.randint(0, num_actions, (batch_size, 1)), torch.rand(batch_size)

    def update():
        with torch.no_grad():
            bootstrap = rewards + 0.99 * target(next_obs).max(1)[0]
        loss = nn.functional.smooth_l1_loss(online(obs).gather(1, actions)[:, 0], bootstrap)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return per_call_us(update, calls)


def main() -> None:
    # Run as a script, this folder comes first on sys.path, and its minatar.py (the MinAtar
    # benchmark) would shadow the minatar package that the MinAtar preset's envs import.
    here = Path(__file__).resolve().parent
    sys.path[:] = [entry for entry in sys.path if Path(entry or ".").resolve() != here]
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8, 16])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--preset", default="cartpole")
    parser.add_argument("--torch", action="store_true", help="also time PyTorch's update of the same CNN (2 threads)")
    args = parser.parse_args()

    trivial = jax.jit(lambda x: x + 1)
    x = jnp.ones(4)
    floor = per_call_us(lambda: np.asarray(trivial(x)), args.calls)
    print(
        f"machine: {platform.machine()}, {jax.device_count()} x {jax.devices()[0].device_kind}, jax {jax.__version__}"
    )
    print(f"floor (trivial jitted call, result fetched): {floor:.1f} us")
    header = ("S", 4), ("host act us", 12), ("device act us", 14), ("x floor", 8), ("train_step us", 14)
    header += ("per seed us", 12), ("bare us", 10), ("x bare", 7), ("q1-q3", 9)
    cfg = get_preset(args.preset)
    torch_us = None
    if args.torch:
        envs = HostEnvs(cfg.env_id, 1, 1, seed=0)
        torch_us = torch_update_us(envs.obs_shape, envs.num_actions, cfg.replay.batch_size, max(20, args.calls // 10))
        envs.close()
        print(
            "PyTorch's update of the same network, 2 threads: "
            + ("not installed" if torch_us is None else f"{torch_us:.1f} us")
        )
        header += (("x torch", 8),) if torch_us else ()
    print(" ".join(f"{name:>{width}}" for name, width in header))
    for num_seeds in args.seeds:
        host_act, device_act, train, bare_update = step_calls(cfg, num_seeds)
        host_us = f"{per_call_us(host_act, args.calls):.1f}" if host_act else "-"
        device_us = per_call_us(device_act, args.calls)
        rounds = alternated_us([train, bare_update], max(40, args.calls // 2))
        train_us, bare_us = np.median(rounds, axis=1)
        bare_us /= num_seeds  # per member-update
        per_seed = train_us / num_seeds
        x_bare = np.quantile(rounds[0] / (rounds[1] * cfg.loop.gradient_steps), [0.25, 0.5, 0.75])
        print(
            f"{num_seeds:>4} {host_us:>12} {device_us:>14.1f} {device_us / floor:>8.1f} {train_us:>14.1f} "
            f"{per_seed:>12.1f} {bare_us:>10.1f} {x_bare[1]:>7.2f} {x_bare[0]:>6.2f}-{x_bare[2]:.2f}"
            + (f" {per_seed / (torch_us * cfg.loop.gradient_steps):>8.2f}" if torch_us else "")
        )


if __name__ == "__main__":
    main()
