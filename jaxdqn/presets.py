"""Named training configurations (``jaxdqn train --preset NAME``).

``cartpole``, ``acrobot`` and ``mountaincar`` are the hyperparameters of CleanRL's published
``dqn_jax.py`` runs (MLP 120-84 ReLU, Adam 2.5e-4, buffer 10k, batch 128, gamma 0.99, one update
every 10 steps, hard target copy every 500 steps = 50 updates, learning starts 10k, epsilon
1 -> 0.05 over half of 500k steps, MSE loss), so results compare with theirs. ``cartpole-fast``
and ``lunarlander`` are Double + Dueling + 3-step; ``cartpole-per`` and ``lunarlander-per`` are
the same with prioritised replay; ``minatar`` and ``atari`` are the papers' DQN settings.
``c51`` is CleanRL's ``c51_jax.py``; ``rainbow``, ``rainbow-minatar`` and ``rainbow-atari`` combine
Double, Dueling, 3-step returns, prioritised replay, C51 and noisy nets (Hessel et al. 2018).
"""

from __future__ import annotations

import dataclasses
import difflib

from jaxdqn.config import (
    AgentConfig,
    ExplorationConfig,
    LoopConfig,
    NetworkConfig,
    OptimizerConfig,
    ReplayConfig,
    TabularConfig,
    TrainConfig,
)

CLEANRL = TrainConfig()  # the defaults are CleanRL's dqn_jax.py settings on CartPole-v1

PRESETS: dict[str, TrainConfig] = {
    "cartpole": CLEANRL,
    "acrobot": dataclasses.replace(CLEANRL, env_id="Acrobot-v1"),
    "mountaincar": dataclasses.replace(CLEANRL, env_id="MountainCar-v0"),
    "cartpole-fast": TrainConfig(
        env_id="CartPole-v1",
        num_seeds=2,
        total_steps=50_000,
        network=NetworkConfig(hidden_sizes=(128, 128), dueling=True),
        optim=OptimizerConfig(learning_rate=1e-3, max_grad_norm=10.0),
        agent=AgentConfig(double=True, loss="huber", target_update_period=1, tau=0.01),
        replay=ReplayConfig(capacity=50_000, batch_size=128, n_step=3, gamma=0.99),
        explore=ExplorationConfig(start_e=1.0, end_e=0.01, exploration_fraction=0.2),
        loop=LoopConfig(
            learning_starts=1_000, train_freq=8, gradient_steps=2, log_every=5_000, eval_every=10_000, eval_episodes=10
        ),
    ),
    "lunarlander": TrainConfig(
        env_id="LunarLander-v3",
        total_steps=500_000,
        network=NetworkConfig(hidden_sizes=(128, 128), dueling=True),
        optim=OptimizerConfig(learning_rate=5e-4, max_grad_norm=10.0),
        agent=AgentConfig(double=True, loss="huber", target_update_period=1, tau=0.005),
        replay=ReplayConfig(capacity=100_000, batch_size=128, n_step=3, gamma=0.99),
        explore=ExplorationConfig(start_e=1.0, end_e=0.02, exploration_fraction=0.15),
        loop=LoopConfig(learning_starts=10_000, train_freq=4, log_every=10_000, eval_every=50_000),
    ),
}


def paper_dqn(
    *,
    capacity: int,
    decay_steps: int,
    target_update_period: int,
    learning_starts: int,
    train_freq: int,
    eval_every: int,
    **top,
) -> TrainConfig:
    """The DQN papers' recipe shared by ``minatar`` and ``atari``: RMSProp 2.5e-4 (squared-gradient
    momentum 0.95, min squared gradient 0.01), Huber loss, batch 32, gamma 0.99, epsilon 1 -> 0.1
    over the first ``decay_steps`` of a schedule of ``top["schedule_steps"]`` (so the decay stays
    whatever --total-steps), evaluation at epsilon 0.05, a replay of ``capacity`` rows; ``top``:
    the other ``TrainConfig`` fields (env, seeds, steps, network)."""
    return TrainConfig(
        replay=ReplayConfig(capacity=capacity, batch_size=32, gamma=0.99),
        optim=OptimizerConfig(name="rmsprop", learning_rate=2.5e-4, rmsprop_decay=0.95),
        agent=AgentConfig(loss="huber", target_update_period=target_update_period),
        explore=ExplorationConfig(start_e=1.0, end_e=0.1, exploration_fraction=decay_steps / top["schedule_steps"]),
        loop=LoopConfig(
            learning_starts=learning_starts,
            train_freq=train_freq,
            log_every=50_000,
            eval_every=eval_every,
            eval_episodes=10,
            eval_epsilon=0.05,
        ),
        **top,
    )


# The MinAtar paper's DQN (Young & Tian 2019): its CNN, buffer 100k, target copy every 1000
# updates, an update every step after 5000, epsilon decay over the first 100k steps.
PRESETS["minatar"] = paper_dqn(
    env_id="MinAtar/Breakout-v1",
    num_seeds=4,
    total_steps=5_000_000,
    schedule_steps=5_000_000,
    network=NetworkConfig(torso="minatar"),
    capacity=100_000,
    decay_steps=100_000,
    target_update_period=1000,
    learning_starts=5_000,
    train_freq=1,
    eval_every=100_000,
)
# The Nature DQN (Mnih et al. 2015) on Atari, with jaxdqn.host.atari's preprocessing: the Nature CNN,
# buffer 1M (each frame stored once), replay start 50k, an update every 4 steps, target copy every
# 10k updates (Nature counts C in parameter updates), epsilon decay over the first 1M steps;
# evaluation on full, unclipped games.
PRESETS["atari"] = paper_dqn(
    env_id="ALE/Pong-v5",
    num_seeds=1,
    total_steps=10_000_000,
    schedule_steps=10_000_000,
    checkpoint_every=500_000,
    network=NetworkConfig(torso="nature"),
    capacity=1_000_000,
    decay_steps=1_000_000,
    target_update_period=10_000,
    learning_starts=50_000,
    train_freq=4,
    eval_every=250_000,
)
# Double + Dueling + n-step + prioritised replay: the uniform presets above with PER switched on
# (Schaul et al.'s proportional variant, alpha 0.6, beta 0.4 -> 1), so each pair compares PER alone.
PRESETS["cartpole-per"] = dataclasses.replace(
    PRESETS["cartpole-fast"], replay=dataclasses.replace(PRESETS["cartpole-fast"].replay, prioritized=True)
)
PRESETS["lunarlander-per"] = dataclasses.replace(
    PRESETS["lunarlander"], replay=dataclasses.replace(PRESETS["lunarlander"].replay, prioritized=True)
)


# CleanRL's c51_jax.py on classic control (CartPole-v1, Acrobot-v1, MountainCar-v0 via --env-id):
# 101 atoms on [-100, 100], Adam 2.5e-4 with epsilon 0.01 / batch size; the rest as ``cartpole``.
PRESETS["c51"] = dataclasses.replace(
    CLEANRL,
    network=dataclasses.replace(CLEANRL.network, distributional=True, num_atoms=101, v_min=-100.0, v_max=100.0),
    optim=dataclasses.replace(CLEANRL.optim, adam_eps=0.01 / CLEANRL.replay.batch_size),
)
RAINBOW_REPLAY = ReplayConfig(n_step=3, gamma=0.99, prioritized=True, alpha=0.5, beta0=0.4)


def rainbow_network(**fields) -> NetworkConfig:
    """Rainbow's head: dueling C51 over 51 atoms, noisy layers with sigma0 0.5; ``fields``: the
    rest (torso, sizes, support)."""
    return NetworkConfig(dueling=True, distributional=True, num_atoms=51, noisy=True, noisy_sigma0=0.5, **fields)


# Rainbow for vector observations (LunarLander-v3; CartPole-v1 via --env-id): the ``lunarlander``
# settings (128-128, Adam 5e-4, Polyak 0.005 every update, batch 128, one update every 4 steps)
# with Rainbow's parts; epsilon is 0 (the noisy layers explore), evaluation greedy on the mean
# weights.
PRESETS["rainbow"] = TrainConfig(
    env_id="LunarLander-v3",
    total_steps=500_000,
    network=rainbow_network(hidden_sizes=(128, 128), v_min=-100.0, v_max=100.0),
    optim=OptimizerConfig(learning_rate=5e-4, adam_eps=1.5e-4, max_grad_norm=10.0),
    agent=AgentConfig(double=True, target_update_period=1, tau=0.005),
    replay=dataclasses.replace(RAINBOW_REPLAY, capacity=100_000, batch_size=128),
    loop=LoopConfig(learning_starts=10_000, train_freq=4, log_every=10_000, eval_every=50_000),
)
# "Revisiting Rainbow" (Obando-Ceron & Castro 2021) on MinAtar: Adam 1e-4 with epsilon 3.125e-4,
# batch 32, buffer 100k, 3-step, 51 atoms, an update every 4 steps, the target copied every 1000
# steps (250 updates), replay start 1000; evaluation as ``minatar``'s (epsilon 0.05), so the two
# compare. Rainbow's parts are Hessel et al.'s (sigma0 0.5, epsilon 0, beta 0.4 -> 1, the support
# [-10, 10]) on the ``minatar`` torso; the paper's configs use sigma0 0.1, epsilon 0.01, beta 0.5,
# no hidden layer and [-100, 100]. MinAtar's rewards are 0 or 1 per step, as clipped Atari's, and
# its episodes' discounted returns-to-go are about 0.3-3: on [-100, 100] the atoms are 4 apart, so
# every value lies between the atoms 0 and 4 (the ``wide-support`` red flag; Benchmarks, MinAtar,
# has the Asterix runs that showed it). A game played well can pass 10 (SpaceInvaders' best seed:
# ``narrow-support`` late in its 1M-step cell).
PRESETS["rainbow-minatar"] = TrainConfig(
    env_id="MinAtar/Breakout-v1",
    num_seeds=4,
    total_steps=5_000_000,
    network=rainbow_network(torso="minatar", v_min=-10.0, v_max=10.0),
    optim=OptimizerConfig(learning_rate=1e-4, adam_eps=3.125e-4),
    agent=AgentConfig(double=True, target_update_period=250),
    replay=dataclasses.replace(RAINBOW_REPLAY, capacity=100_000, batch_size=32),
    loop=LoopConfig(
        learning_starts=1_000, train_freq=4, log_every=50_000, eval_every=100_000, eval_episodes=10, eval_epsilon=0.05
    ),
)
# Hessel et al. 2018 on Atari (meant for a GPU): Adam 6.25e-5 with epsilon 1.5e-4, batch 32,
# 3-step, alpha 0.5, beta 0.4 -> 1, 51 atoms on [-10, 10], sigma0 0.5, an update every 4 agent
# steps, the target copied every 8,000 agent steps (32k frames: 2,000 updates), replay start 20k
# agent steps; the Nature CNN, buffer and evaluation of the ``atari`` preset.
PRESETS["rainbow-atari"] = dataclasses.replace(
    PRESETS["atari"],
    network=rainbow_network(torso="nature", v_min=-10.0, v_max=10.0),
    optim=OptimizerConfig(learning_rate=6.25e-5, adam_eps=1.5e-4),
    agent=AgentConfig(double=True, target_update_period=2_000),
    replay=dataclasses.replace(RAINBOW_REPLAY, capacity=1_000_000, batch_size=32),
    explore=ExplorationConfig(),
    loop=dataclasses.replace(PRESETS["atari"].loop, learning_starts=20_000, train_freq=4),
)


# ``jaxdqn tabular --preset NAME``: toy-text envs, Q-learning (``--algo`` picks another update).
# FrozenLake: gamma 0.99, epsilon 1 -> 0.01 over half the run; the slippery lakes need many more
# steps and a smaller step size than the deterministic ones. CliffWalking: Sutton and Barto's
# Example 6.6 (epsilon 0.1 throughout, alpha 0.5, undiscounted). Taxi: gamma 0.99, alpha 0.1.
TABULAR_PRESETS: dict[str, TabularConfig] = {
    "frozenlake": TabularConfig(env_id="FrozenLake-v1", total_steps=200_000, alpha=0.05, end_e=0.01, eval_every=20_000),
    "frozenlake-deterministic": TabularConfig(
        env_id="jaxdqn/FrozenLakeDeterministic-v1", total_steps=20_000, alpha=0.5, end_e=0.01, eval_every=2_000
    ),
    "frozenlake8x8": TabularConfig(
        env_id="FrozenLake8x8-v1", total_steps=1_000_000, alpha=0.05, end_e=0.01, eval_every=100_000
    ),
    "frozenlake8x8-deterministic": TabularConfig(
        env_id="jaxdqn/FrozenLake8x8Deterministic-v1", total_steps=100_000, alpha=0.5, end_e=0.01, eval_every=10_000
    ),
    "cliffwalking": TabularConfig(
        env_id="CliffWalking-v1",
        total_steps=20_000,
        gamma=1.0,
        alpha=0.5,
        start_e=0.1,
        end_e=0.1,
        eval_every=2_000,
        eval_episodes=1,
    ),
    "taxi": TabularConfig(env_id="Taxi-v4", total_steps=200_000, alpha=0.1, end_e=0.01, eval_every=20_000),
}


def lookup(name: str, presets: dict):
    """The preset called ``name`` in ``presets``; an unknown name lists the close matches and all."""
    if name not in presets:
        close = difflib.get_close_matches(name, presets, n=3, cutoff=0.4)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise ValueError(f"preset={name!r} is unknown.{hint} Available presets: {', '.join(presets)}.")
    return presets[name]


def get_preset(name: str) -> TrainConfig:
    """The ``jaxdqn train`` preset called ``name``."""
    return lookup(name, PRESETS)


def get_tabular_preset(name: str) -> TabularConfig:
    """The ``jaxdqn tabular`` preset called ``name``."""
    return lookup(name, TABULAR_PRESETS)
