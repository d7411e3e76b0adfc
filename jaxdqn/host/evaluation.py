"""``jaxdqn eval``: evaluate every seed of a saved run from one of its checkpoints, and
optionally record a video of seed 0 with gymnasium's ``RecordVideo``."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

from jaxdqn.agent.agent import QFunction
from jaxdqn.builder import network_from
from jaxdqn.config import require, require_finite, require_int, train_config_from_dict
from jaxdqn.core import greedy_program
from jaxdqn.host.checkpoint import RunCheckpoints
from jaxdqn.host.envs import HostEnvs, check_same_observations, host_obs_dtype, make_env
from jaxdqn.host.loop import evaluate
from jaxdqn.host.metrics import evaluation_result, summarize
from jaxdqn.host.tabular import TABLES, evaluate_tables


def check_video_path(video) -> None:
    """``video`` must be a ``.mp4`` path and moviepy (the ``video`` extra) importable."""
    require(str(video).endswith(".mp4"), "video", str(video), "it must be a file path ending in .mp4")
    try:
        import moviepy  # noqa: F401 - RecordVideo encodes with it
    except ImportError as error:
        raise ValueError(
            "video= needs the moviepy package, which is not installed; pip install -e '.[video]'."
        ) from error


def record_video(cfg, greedy_actions, params, path: Path, epsilon: float, seed: int) -> Path:
    """One episode of the policy ``params`` (one member's tree, leaves ``[1, *shape]``) on an
    evaluation env of ``cfg`` (a ``TrainConfig``) as ``path`` (mp4), epsilon-greedy as in
    ``evaluate``; returns the path."""
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "video"  # a new folder: RecordVideo warns about existing ones
        env = gym.wrappers.RecordVideo(
            make_env(cfg.env_id, training=False, env_cfg=cfg.env, render_mode="rgb_array"),
            str(folder),
            episode_trigger=lambda _: True,
            name_prefix="eval",
        )
        obs, _ = env.reset(seed=seed)
        dtype = host_obs_dtype(env.observation_space)
        done = False
        while not done:
            action = int(np.asarray(greedy_actions(params, np.asarray(obs, dtype)[None, None]))[0, 0])
            if epsilon > 0 and rng.uniform() < epsilon:
                action = int(rng.integers(env.action_space.n))  # type: ignore[attr-defined]
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        env.close()
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(next(folder.glob("*.mp4")), path)
    return path


def evaluate_run(
    run_dir,
    *,
    episodes: int = 10,
    epsilon: float = 0.0,
    checkpoint: int | None = None,
    video=None,
    seed: int = 0,
) -> dict:
    """Evaluate every seed of the run in ``run_dir`` at ``checkpoint`` (default: the latest), or
    of a ``jaxdqn tabular`` run its final tables (``jaxdqn.host.tabular.evaluate_tables``).

    Each seed plays ``episodes`` episodes (in parallel envs, seeded from ``seed``); with
    ``epsilon > 0`` each action is uniform w.p. epsilon. Returns ``returns [S][episodes]``,
    ``per_seed`` mean and std, and ``over_seeds``: the mean, std, IQM and 95% bootstrap CI of
    the per-seed means. For a sweep the rows are its members (setting-major) and ``settings``
    holds each setting's values with the statistics over its seeds. ``video``: also record one
    episode of seed 0 (of the first setting) as this mp4 file.
    """
    require_int("episodes", episodes, 1)
    require_finite("epsilon", epsilon, 0.0, 1.0)
    require_int("seed", seed, 0)
    if (Path(run_dir) / TABLES).is_file():  # a jaxdqn tabular run
        if checkpoint is not None or video is not None:
            raise ValueError(
                f"run_dir={str(run_dir)!r} is a tabular run: it keeps its final tables only (no checkpoint=, video=)."
            )
        return evaluate_tables(run_dir, episodes, epsilon, seed)
    if video is not None:
        check_video_path(video)
    checkpoints = RunCheckpoints(run_dir, create=False)
    try:
        # the newest checkpoint that can be read, or the one asked for
        step, cfg, settings, params = checkpoints.read(
            checkpoint,
            lambda step: (
                step,
                train_config_from_dict(checkpoints.restore_config(step)),
                checkpoints.restore_meta(step).get("settings"),  # a sweep's, else None
                checkpoints.restore_params(step),
            ),
        )
    finally:
        checkpoints.close()
    groups = len(settings or [{}])
    envs = HostEnvs(
        cfg.env_id, cfg.num_seeds, episodes, seed=seed, groups=groups, training=False, first_seed=cfg.first_seed,
        env_cfg=cfg.env,
    )  # fmt: skip
    try:
        with make_env(cfg.env_id, training=True, env_cfg=cfg.env) as trained_on:  # what the network was built for
            check_same_observations(cfg.env_id, trained_on.observation_space, envs.observation_space)
        # greedy actions need the network only: the run's learner, actor and sampler (a fork's,
        # perhaps not registered in this process) are not built
        network = network_from(cfg, envs.num_actions, envs.obs_shape, envs.num_states)
        greedy_actions = greedy_program(QFunction(network))
        returns = evaluate(greedy_actions, params, envs, epsilon, seed)
    finally:
        envs.close()
    result = evaluation_result(run_dir, cfg.env_id, step, episodes, epsilon, seed, returns)
    if settings is not None:
        means = returns.mean(axis=1).reshape(len(settings), cfg.num_seeds)
        result["settings"] = [{"params": values, **summarize(m)} for values, m in zip(settings, means)]
    if video is not None:
        result["video"] = str(
            record_video(cfg, greedy_actions, jax.tree.map(lambda leaf: leaf[:1], params), Path(video), epsilon, seed)
        )
    return result
