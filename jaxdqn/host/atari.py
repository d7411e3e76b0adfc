"""Atari (ale-py) with the Nature-DQN preprocessing, built from gymnasium's own wrappers (host).

``preprocess(env, training)`` applies ``AtariPreprocessing`` (up to 30 no-op starts, frame skip
4 with the max over the last two frames, grayscale 84x84 uint8), then, for training only, a life
loss ends the episode (``LifeLossEpisodes``) and rewards are clipped to their sign
{-1, 0, 1}; evaluation plays full episodes with the game's own score. Last, ``stack_frames``
stacks the last 4 frames channels-last, ``[84, 84, 4]``, the layout of every pixel input here
(MinAtar grids are ``[10, 10, C]``), so the replay can store each frame once and rebuild the
stacks (``make_replay(frame_stack=4)``).

A life loss in training ends the episode as in Nature DQN: it is ``terminated`` (no bootstrap),
and the reset that follows continues the same game (``LifeLossEpisodes``). gymnasium's own
``terminal_on_life_loss`` would restart the game at every lost life, so training would only ever
see the first life.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

FRAME_STACK = 4
SCREEN_SIZE = 84
FRAME_SKIP = 4
NOOP_MAX = 30


def is_atari(env_id: str) -> bool:
    """Whether ``env_id`` is an ale-py env (``ALE/Pong-v5``, ``PongNoFrameskip-v4``, ...)."""
    return env_id in gym.registry and "ale_py" in str(gym.spec(env_id).entry_point)


def register_envs(env_id: str) -> None:
    """Register ale-py's envs, or raise ``ValueError`` naming the ``atari`` extra."""
    try:
        import ale_py
    except ImportError as error:
        raise ValueError(
            f"env_id={env_id!r} needs the ale-py package, which is not installed; pip install -e '.[atari]'."
        ) from error
    gym.register_envs(ale_py)


def base_kwargs(env_id: str) -> dict:
    """``gym.make`` arguments for the raw env: one frame per step, since ``AtariPreprocessing``
    does the frame skipping (``ALE/*-v5`` skips 4 by default)."""
    return {} if gym.spec(env_id).kwargs.get("frameskip", 1) == 1 else {"frameskip": 1}


def stack_frames(env: gym.Env, num_frames: int = FRAME_STACK) -> gym.Env:
    """The last ``num_frames`` observations ``[H, W]`` stacked channels-last, ``[H, W, K]``
    (``FrameStackObservation``, padding an episode's start with its first frame)."""
    env = gym.wrappers.FrameStackObservation(env, num_frames, padding_type="reset")
    space = env.observation_space
    low, high = np.moveaxis(space.low, 0, -1), np.moveaxis(space.high, 0, -1)  # type: ignore[attr-defined]
    channels_last = gym.spaces.Box(low, high, dtype=space.dtype)  # type: ignore[arg-type]
    return gym.wrappers.TransformObservation(env, lambda obs: np.moveaxis(obs, 0, -1), channels_last)


class LifeLossEpisodes(gym.Wrapper):
    """Episodes that end at each lost life while the game goes on: a step that loses a life is
    ``terminated``, and the next ``reset`` continues the game with one no-op step, unless the
    game is over (then it resets for real)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.lives, self.game_over = 0, True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        lives = self.env.unwrapped.ale.lives()  # type: ignore[attr-defined]
        life_lost, self.lives = lives < self.lives, lives
        return obs, reward, terminated or life_lost, truncated, info

    def reset(self, **kwargs):
        if not self.game_over:
            obs, _, terminated, truncated, info = self.env.step(0)  # NOOP
            self.game_over = terminated or truncated
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
            self.game_over = False
        self.lives = self.env.unwrapped.ale.lives()  # type: ignore[attr-defined]
        return obs, info


def preprocess(env: gym.Env, training: bool) -> gym.Env:
    """The Nature-DQN preprocessing of a raw (frameskip 1) Atari env -> ``[84, 84, 4]`` uint8."""
    env = gym.wrappers.AtariPreprocessing(
        env,
        noop_max=NOOP_MAX,
        frame_skip=FRAME_SKIP,
        screen_size=SCREEN_SIZE,
        terminal_on_life_loss=False,  # LifeLossEpisodes, for training
        grayscale_obs=True,
        scale_obs=False,
    )
    if training:
        env = LifeLossEpisodes(env)
        env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(float(r))))
    return stack_frames(env)
