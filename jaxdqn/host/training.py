"""``jaxdqn.train(config)`` and ``jaxdqn.resume(run_dir)``: build envs, agent, replay and core
from a ``TrainConfig``, run the loop, write the output folder and return the summary.

Output contract (``cfg.out``): ``config.json`` (the resolved config), ``metrics.jsonl`` (one
object per event, always with ``step`` and ``seed``), ``summary.json``, ``checkpoints/STEP/``
(see ``jaxdqn.host.checkpoint``) and, with ``tensorboard``, ``tensorboard/``.

Resuming restores the latest checkpoint (train state, loop state, envs) and cuts
``metrics.jsonl`` back to the bytes it had when that checkpoint was saved before appending, so a
run killed and resumed writes the same rows and ends with the same parameters as one that was
never stopped (bit for bit under the single-thread XLA flags). Envs that cannot be pickled
restart their episodes instead: the step each env was in is lost, so its pending replay row is
marked RESET (never a transition, and n-step windows stop before it), and the run warns once.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import sys
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from jaxdqn import core as core_lib
from jaxdqn.builder import build_core
from jaxdqn.config import SWEEPABLE, TrainConfig, train_config_from_dict, with_hyper
from jaxdqn.host import counts, distributed, red_flags
from jaxdqn.host.checkpoint import RunCheckpoints
from jaxdqn.host.counts import StateCounts
from jaxdqn.host.envs import HostEnvs, check_same_observations
from jaxdqn.host.faults import disk_is_full
from jaxdqn.host.loop import LoopSettings, LoopState, run_stage, training_loop
from jaxdqn.host.metrics import summarize, tensorboard_writer_class
from jaxdqn.host.rewards import RewardTransform
from jaxdqn.host.runs import read_rows
from jaxdqn.host.trackers import CheckpointSaver, LatestEvaluations, Outputs, RedFlags, Tracker
from jaxdqn.members import TrainState


class TrainResult(NamedTuple):
    summary: dict
    state: TrainState  # leading axis: members, setting-major (member k * num_seeds + i)
    config: TrainConfig
    settings: list  # the sweep's settings (dicts of sweep name -> value); [{}] for a plain run


def train(cfg: TrainConfig, *, progress: bool = True) -> TrainResult:
    """Train ``cfg.num_seeds`` seeds side by side; write ``cfg.out`` if set; return the summary.

    Bad input (unknown env id, non-Discrete actions, non-Box observations, an ``out`` that
    already holds checkpoints) raises before any compute; NaN/Inf in observations, rewards or
    the loss raises ``NonFiniteError``.
    """
    return run(cfg, resuming=False, progress=progress)


def sweep(cfg: TrainConfig, settings: list[dict], *, progress: bool = True) -> TrainResult:
    """Train every setting x ``cfg.num_seeds`` seeds in one process: members ``(k, i)`` run
    ``cfg`` with ``settings[k]`` (``jaxdqn.config.SWEEPABLE`` fields -> values) and seed ``i``,
    with the key and env streams of seed ``i`` of a plain run, so each is comparable with it.

    Besides the run folder of ``train``: ``sweep.json`` (the settings), ``sweep.csv`` (final
    eval return per setting over seeds) and, in ``summary.json``, ``members`` and ``settings``.
    """
    return run(cfg, resuming=False, progress=progress, settings=settings)


def resume(run_dir, *, total_steps: int | None = None, progress: bool = True) -> TrainResult:
    """Continue the run saved in ``run_dir`` from its latest checkpoint, to its own
    ``total_steps`` or to ``total_steps`` (the schedules keep their original horizon)."""
    checkpoints = RunCheckpoints(run_dir, create=False)
    try:
        step, saved, settings = checkpoints.read(  # the newest that can be read
            None,
            lambda step: (
                step,
                train_config_from_dict(checkpoints.restore_config(step)),
                checkpoints.restore_meta(step).get("settings"),
            ),
        )
    finally:
        checkpoints.close()
    total = saved.total_steps if total_steps is None else total_steps
    if total // saved.num_envs <= step // saved.num_envs:
        raise ValueError(
            f"total_steps={total} leaves nothing to do: the run in {run_dir} is at step {step}; "
            f"pass a larger total_steps to extend it."
        )
    cfg = dataclasses.replace(
        saved,
        total_steps=total,
        schedule_steps=saved.schedule_steps if total == saved.total_steps else saved.schedule_horizon,
        out=str(run_dir),
    )
    return run(cfg, resuming=True, progress=progress, settings=settings)


def replay_bytes(state: TrainState) -> int:
    """Bytes of the replay state of all members: storage, cursor and, if any, the sum tree."""
    return int(sum(leaf.nbytes for leaf in jax.tree.leaves(state.replay)))


# Where each sweepable config field (``jaxdqn.config.SWEEPABLE``) lives in a member's state
# (``jaxdqn.state_paths``): the one map from the config to the pieces' leaves. ``None``: read on
# the host (the count bonus's scale). A sweep name ``learner.NAME`` is the learner's own value
# ``NAME`` (``Learner.hyperparameters``), which no config field holds.
STATE_PATHS: dict[str, tuple[str, ...] | None] = {
    "learning_rate": ("agent", "opt_state", "hyperparams", "learning_rate"),
    "max_grad_norm": ("agent", "opt_state", "hyperparams", "max_grad_norm"),
    "tau": ("agent", "hyper", "tau"),
    "target_update_period": ("agent", "hyper", "target_update_period"),
    "huber_delta": ("agent", "learner_hyper", "huber_delta"),
    "gamma": ("replay_hyper", "gamma"),
    "alpha": ("replay_hyper", "alpha"),
    "beta0": ("replay_hyper", "beta0"),
    "count_beta": None,
    **{name: ("actor_hyper", name) for name in SWEEPABLE if SWEEPABLE[name][0] == "explore" and name != "count_beta"},
}
LEARNER_PREFIX = "learner."


def member_configs(cfg: TrainConfig, settings: list[dict]) -> list[TrainConfig]:
    """``cfg`` with each setting's config fields, one per setting, each validated as a
    ``TrainConfig``; all settings must name the same hyperparameters (they share one program,
    ``program_config``)."""
    if len({frozenset(values) for values in settings}) > 1:
        raise ValueError(f"settings={settings!r}: every setting must name the same hyperparameters.")
    for name in settings[0]:
        if name not in STATE_PATHS and not (name.startswith(LEARNER_PREFIX) and len(name) > len(LEARNER_PREFIX)):
            raise ValueError(
                f"settings name {name!r}, which is not a sweepable hyperparameter: choose from "
                f"{', '.join(STATE_PATHS)}, or learner.NAME for a value the learner declares."
            )
    return [with_hyper(cfg, values) for values in settings]


def member_values(cfg: TrainConfig, settings: list[dict]) -> dict[tuple[str, ...], np.ndarray]:
    """State path -> ``[K * S]`` float32 values (setting-major) of every hyperparameter the
    settings name, for ``Core.init``: a config field's value as its member's config has it (no
    clipping -> an infinite norm), a ``learner.NAME`` value as given (a finite number)."""
    configs = member_configs(cfg, settings)
    values = {}
    for name in settings[0]:
        if name.startswith(LEARNER_PREFIX):
            path: tuple[str, ...] | None = ("agent", "learner_hyper", name[len(LEARNER_PREFIX) :])
            per_setting = [finite_setting(name, setting[name]) for setting in settings]
        else:
            path, (section, field) = STATE_PATHS[name], SWEEPABLE[name]
            per_setting = [getattr(getattr(member, section), field) for member in configs]
            per_setting = [math.inf if value is None else float(value) for value in per_setting]
        if path is not None:
            values[path] = np.repeat(np.asarray(per_setting, np.float32), cfg.num_seeds)
    return values


def finite_setting(name: str, value) -> float:
    """``value`` as a float, or a ``ValueError`` naming it unless it is a finite number."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise ValueError(f"{name}={value!r} must be a finite number.")
    return number


def member_field(cfg: TrainConfig, settings: list[dict], section: str, field: str) -> np.ndarray:
    """``[K * S]`` float32: each member's ``section.field`` (setting-major), for what the host
    reads per member (the count bonus's scale, the red-flag checks' discount)."""
    per_setting = [getattr(getattr(member, section), field) for member in member_configs(cfg, settings)]
    return np.repeat(np.asarray(per_setting, np.float32), cfg.num_seeds)


def program_config(cfg: TrainConfig, settings: list[dict]) -> TrainConfig:
    """The config whose program serves every member: the first setting's (they differ in
    their hyperparameters' values only), clipping gradients if any setting clips. Members without clipping
    then clip at an infinite norm, which ``optax.clip_by_global_norm`` leaves unchanged, so each
    member still trains as its plain run."""
    configs = member_configs(cfg, settings)
    program = configs[0]
    norms = [member.optim.max_grad_norm for member in configs]
    clipping = [norm for norm in norms if norm is not None]
    if program.optim.max_grad_norm is None and clipping:
        program = dataclasses.replace(program, optim=dataclasses.replace(program.optim, max_grad_norm=clipping[0]))
    return program


def label_members(rows: list[dict], num_seeds: int, first_seed: int, is_sweep: bool) -> list[dict]:
    """The loop's member index ``seed`` (of this process's ``num_seeds`` seeds from
    ``first_seed``, setting-major) becomes the seed's index in the run and, in a sweep,
    ``setting`` too."""
    if not is_sweep:
        return [{**row, "seed": first_seed + row["seed"]} for row in rows] if first_seed else rows
    return [{**row, "setting": row["seed"] // num_seeds, "seed": first_seed + row["seed"] % num_seeds} for row in rows]


def sweep_summary(settings: list[dict], final: list[float], num_seeds: int) -> dict:
    """``members`` (params, setting, seed, final eval return) and per-setting statistics."""
    members = [
        {"setting": m // num_seeds, "seed": m % num_seeds, "params": settings[m // num_seeds], "final_eval_return": r}
        for m, r in enumerate(final)
    ]
    per_setting = [
        {"setting": k, "params": values, **summarize(final[k * num_seeds : (k + 1) * num_seeds])}
        for k, values in enumerate(settings)
    ]
    return {"members": members, "settings": per_setting}


def write_sweep_csv(path: Path, per_setting: list[dict]) -> None:
    """One row per setting: its index, the swept values, and mean, std, IQM over seeds."""
    names = list(per_setting[0]["params"])
    with open(path, "w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file)
        writer.writerow(["setting", *names, "mean", "std", "iqm"])
        for row in per_setting:
            writer.writerow([row["setting"], *(row["params"][n] for n in names), row["mean"], row["std"], row["iqm"]])


def restart_envs(cfg: TrainConfig, core: core_lib.Core, envs: HostEnvs, state: TrainState, loop: LoopState):
    """Fresh episodes for a run restored without env state: each env's newest replay row is
    marked RESET (its successor is lost) and the envs reset with a seed drawn from the run seed
    and step."""
    warnings.warn(
        f"env_id={cfg.env_id!r}: the checkpoint holds no env state (these envs cannot be pickled), so the "
        "resumed run restarts their episodes; the interrupted episodes are not logged.",
        stacklevel=3,
    )
    seed = int(np.random.SeedSequence([cfg.seed, loop.iteration]).generate_state(1)[0])
    fresh = LoopState.begin(envs.reset(seed=seed), loop.iteration, loop.num_evals)
    fresh.metrics, fresh.noise, fresh.scheduled = loop.metrics, loop.noise, loop.scheduled
    fresh.network_noise, fresh.count_codes, fresh.count_visits = loop.network_noise, loop.count_codes, loop.count_visits
    fresh.reward_stats, fresh.reward_normalizer = loop.reward_stats, loop.reward_normalizer
    return core.mark_newest_reset(state), fresh


class Started(NamedTuple):
    """Where a run's loop starts: the train state, the loop state (``None``: a fresh start), the
    wall time and ``metrics.jsonl`` bytes of the run before a resume."""

    state: TrainState
    loop: LoopState | None
    wall_s: float
    metrics_bytes: int


def loop_settings(cfg: TrainConfig) -> LoopSettings:
    """What the loop reads of ``cfg``."""
    loop = cfg.loop
    return LoopSettings(
        total_steps=cfg.total_steps,
        num_envs=cfg.num_envs,
        seed=cfg.seed,
        learning_starts=loop.learning_starts,
        train_freq=loop.train_freq,
        log_every=loop.log_every,
        eval_every=loop.eval_every,
        eval_epsilon=loop.eval_epsilon,
        checkpoint_every=cfg.checkpoint_every,
        replay_capacity=cfg.replay.capacity,
    )


def reward_processors(cfg: TrainConfig, envs: HostEnvs, count_beta: np.ndarray, seed_index) -> list:
    """The run's reward processors (``jaxdqn.host.processors``), in order: ``EnvConfig``'s
    transform where it has one, then the count-based bonus where some member's ``count_beta
    [M]`` is positive."""
    processors: list = [RewardTransform(cfg.env, cfg.replay.gamma, envs.shape)] if cfg.env.transforms else []
    visit_counts = state_counts(cfg, envs, count_beta, seed_index)
    return processors + ([visit_counts] if visit_counts is not None else [])


def state_counts(cfg: TrainConfig, envs: HostEnvs, beta: np.ndarray, seed_index) -> StateCounts | None:
    """The visit counts of count-based exploration where some member's ``count_beta`` is
    positive (``beta [M]``, members of seed indices ``seed_index [M]``), else ``None``."""
    if not (beta > 0).any():
        return None
    if distributed.is_multi_process():
        raise ValueError(
            f"count_beta={float(beta.max())} is not supported in a multi-host run yet: its visit tables are "
            "per-process host state; run count-based exploration in one process."
        )
    size = int(np.prod(envs.obs_shape))
    return StateCounts(counts.projections(cfg.seed, seed_index, cfg.explore.count_bits, size), beta)


def run_settings_flags(cfg: TrainConfig, settings: list[dict] | None, envs: HostEnvs, show: bool) -> list[dict]:
    """The settings red flags of the run (of each setting of a sweep, labelled with it), each
    printed as a line when ``show`` (by the first process of a multi-host run)."""
    rows = red_flags.run_settings_flags(cfg, settings, envs.obs_shape, envs.obs_dtype, envs.frame_stack)
    if show and distributed.is_main():
        for row in rows:
            print(red_flags.describe(row), file=sys.stderr)
    return rows


def red_flag_tracker(
    cfg: TrainConfig,
    local: TrainConfig,
    settings: list[dict],
    first_seed: int,
    is_sweep: bool,
    resumed_out: Path | None,
    started: Started,
) -> RedFlags:
    """The live red-flag checks of this process's members, labelled as ``label_members`` labels
    their rows, each with its own discount; a resumed run's checks go on from the rows it had
    written in ``resumed_out``."""
    gamma = member_field(local, settings, "replay", "gamma")
    num_seeds = local.num_seeds
    labels = [(m // num_seeds if is_sweep else None, first_seed + m % num_seeds) for m in range(len(gamma))]
    monitor = red_flags.Monitor(cfg, labels, gamma)
    earlier = None
    if resumed_out and (resumed_out / "metrics.jsonl").exists():
        earlier = monitor.replay(written_rows(resumed_out / "metrics.jsonl", started.metrics_bytes))
    return RedFlags(monitor, earlier)


def written_rows(path: Path, size: int) -> list[dict]:
    """The rows of the first ``size`` bytes of a ``metrics.jsonl`` (what a checkpoint kept)."""
    with open(path, "rb") as file:
        text = file.read(size).decode("utf-8")
    return [json.loads(line) for line in text.splitlines() if line]


def start_run(cfg, core, envs, eval_envs, init_args, checkpoints: RunCheckpoints | None, resuming: bool) -> Started:
    """Initialise the state (the update and the evaluation compiling meanwhile on the other
    core) and, when ``resuming``, restore the latest checkpoint over it (and the envs' state, or
    fresh episodes where it was not saved)."""
    eval_obs = jax.ShapeDtypeStruct((*eval_envs.shape, *envs.obs_shape), envs.obs_dtype)
    core.compile_ahead(init_args, run_stage(loop_settings(cfg), envs).spec(), eval_obs)
    state = core.init(*init_args)
    if not (checkpoints and resuming):
        return Started(state, None, 0.0, 0)
    restored = checkpoints.restore(state)
    state, start = restored.state, restored.loop
    if restored.meta["envs"] is None:
        state, start = restart_envs(cfg, core, envs, state, start)
    else:
        envs.set_state(restored.meta["envs"])
    return Started(state, start, restored.meta["wall_s"], restored.meta["metrics_bytes"])


def run_summary(cfg: TrainConfig, steps: int, sps: float, wall_s: float, state, final: list, settings, is_sweep):
    """``summary.json``'s content, with the totals of all processes (``acting`` is added by
    ``run``: ``host`` where the network acted in numpy, else ``device``)."""
    totals = distributed.gather([sps, wall_s, replay_bytes(state)])  # [P, 3], float64
    summary = {
        "env_id": cfg.env_id,
        "num_seeds": cfg.num_seeds,
        "total_steps": steps,
        "wall_s": float(totals[:, 1].max()),
        "sps": float(totals[:, 0].sum()),
        "final_eval_return": final,
        "eval_episodes": cfg.loop.eval_episodes,
        "replay_bytes": int(totals[:, 2].sum()),
    }
    if is_sweep:
        summary.update(sweep_summary(settings, final, cfg.num_seeds))
    else:
        summary["final_eval_return_stats"] = summarize(final)
    return summary


def write_run_dir(run_dir: Path, out: Path, summary: dict) -> None:
    """Process 0's merged outputs: ``metrics.jsonl`` of all processes (a multi-host run),
    ``summary.json`` and, for a sweep, ``sweep.csv``."""
    if run_dir != out:  # a multi-host run: the merged folder beside the processes' parts
        distributed.merge_metrics(run_dir)
        merged = read_rows(run_dir)
        own = [row for row in summary["red_flags"] if "seed" not in row]  # the settings flags
        summary["red_flags"] = own + [row for row in merged if "red_flag" in row]
        for name in ("config.json", "sweep.json"):
            if (out / name).exists():
                (run_dir / name).write_text((out / name).read_text())
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if "settings" in summary:
        write_sweep_csv(run_dir / "sweep.csv", summary["settings"])


@contextlib.contextmanager
def write_faults(checkpoints: RunCheckpoints | None, out: Path | None):
    """A full disk while the run writes its files (``metrics.jsonl``, ``config.json``,
    TensorBoard, ``summary.json``) becomes the ``RunFault`` that says so, naming the newest
    complete checkpoint and the ``--resume`` command; a failed save says so itself."""
    try:
        yield
    except OSError as error:
        if checkpoints is None or not disk_is_full(error):
            raise
        raise checkpoints.fault(f"the run's files could not be written in {out}", error) from error


def close_all(closables, *, quietly: bool) -> None:
    """Close each of ``closables`` (``None`` skipped), every one even when one fails; the first
    failure is raised after, unless ``quietly``: an error is already on its way out, and a failed
    close is its consequence (a full disk fails the flush of ``metrics.jsonl`` too)."""
    first = None
    for closable in closables:
        if closable is None:
            continue
        try:
            closable.close()
        except Exception as error:
            first = first or error
    if first is not None and not quietly:
        raise first


def open_checkpoints(cfg: TrainConfig, resuming: bool) -> tuple[Path | None, Path | None, RunCheckpoints | None]:
    """The run folder, this process's output folder in it and the checkpoints of all processes
    (all ``None`` without ``cfg.out``); a fresh run refuses a folder that holds checkpoints."""
    run_dir = Path(cfg.out) if cfg.out else None
    out = distributed.process_dir(run_dir) if run_dir else None
    checkpoints = RunCheckpoints(run_dir, cfg.checkpoint_keep) if run_dir else None
    if checkpoints and not resuming and checkpoints.steps():
        checkpoints.close()
        raise ValueError(
            f"out={cfg.out!r} already holds checkpoints of a run; continue it with jaxdqn train --resume "
            f"{cfg.out} (jaxdqn.resume), or choose another out."
        )
    return run_dir, out, checkpoints


def run_envs(cfg: TrainConfig, num_seeds: int, first_seed: int, groups: int) -> tuple[HostEnvs, HostEnvs]:
    """The training envs and the evaluation envs (seeded apart) of this process's members."""
    envs = HostEnvs(cfg.env_id, num_seeds, cfg.num_envs, cfg.seed, groups, first_seed=first_seed, env_cfg=cfg.env)
    eval_envs = HostEnvs(
        cfg.env_id, num_seeds, cfg.loop.eval_episodes, cfg.seed + 1, groups, False, first_seed, env_cfg=cfg.env
    )
    return envs, eval_envs


def run(cfg: TrainConfig, *, resuming: bool, progress: bool = True, settings: list[dict] | None = None) -> TrainResult:
    """A fresh run, or with ``resuming`` the continuation of the one saved in ``cfg.out``;
    ``settings`` makes it a sweep (see ``sweep``). In a multi-host run (``jaxdqn.host.distributed``)
    this process runs its block of the seeds into ``cfg.out/process-P/`` and process 0 writes
    the merged outputs."""
    is_sweep = settings is not None
    settings = settings if is_sweep else [{}]
    if not settings:
        raise ValueError("settings=[] is invalid: a sweep needs at least one setting.")
    block_start, num_seeds = distributed.seed_block(cfg.num_seeds)
    first_seed = cfg.first_seed + block_start  # this process's first seed, in the run's numbering
    local = dataclasses.replace(cfg, num_seeds=num_seeds)  # this process's seeds
    values = member_values(local, settings)  # validates every setting before any compute
    num_members = len(settings) * num_seeds
    if cfg.tensorboard:
        tensorboard_writer_class()  # fails now, naming the extra, if tensorboardX is missing
    run_dir, out, checkpoints = open_checkpoints(cfg, resuming)
    groups = len(settings)
    envs, eval_envs = run_envs(cfg, num_seeds, first_seed, groups)
    outputs, failed = None, True
    with write_faults(checkpoints, out), contextlib.ExitStack() as closing:
        closing.callback(lambda: close_all((outputs, checkpoints, envs, eval_envs), quietly=failed))
        check_same_observations(cfg.env_id, envs.observation_space, eval_envs.observation_space)
        core = build_core(
            program_config(local, settings),
            envs.num_actions,
            num_members,
            envs.obs_shape,
            envs.frame_stack,
            envs.num_states,
        )
        settings_flags = run_settings_flags(cfg, settings if is_sweep else None, envs, progress)
        seed_index = np.tile(np.arange(first_seed, first_seed + num_seeds), groups)
        keys = core_lib.member_keys(cfg.seed, seed_index)
        init_args = (keys, np.zeros(envs.obs_shape, envs.obs_dtype), values)
        processors = reward_processors(local, envs, member_field(local, settings, "explore", "count_beta"), seed_index)
        started = start_run(local, core, envs, eval_envs, init_args, checkpoints, resuming)
        state = started.state
        steps = first_step = started.loop.iteration * cfg.num_envs if started.loop else 0
        flags = red_flag_tracker(cfg, local, settings, first_seed, is_sweep, out if resuming else None, started)
        outputs = Outputs(
            cfg,
            out,
            settings if is_sweep else None,
            first_step=first_step,
            metrics_bytes=started.metrics_bytes,
            resuming=resuming,
            progress=progress,
            num_members=num_members,
        )
        latest = LatestEvaluations()
        trackers: list[Tracker] = [flags, outputs, latest]
        if checkpoints:
            sweep_settings = settings if is_sweep else None
            trackers.append(CheckpointSaver(checkpoints, outputs, envs, cfg, sweep_settings, started.wall_s))
        clock = time.perf_counter()
        for update in training_loop(loop_settings(local), core, state, envs, eval_envs, started.loop, processors):
            state, steps = update.state, update.step
            rows = label_members(update.rows, num_seeds, first_seed, is_sweep)
            for tracker in trackers:
                rows = rows + tracker.observe(update, rows)
        elapsed = time.perf_counter() - clock
        failed = False
    final = distributed.gather([latest.by_member[m] for m in range(num_members)])
    final = distributed.setting_major(final, groups).tolist()
    sps = (steps - first_step) * num_members / elapsed
    summary = run_summary(cfg, steps, sps, started.wall_s + elapsed, state, final, settings, is_sweep)
    summary["acting"] = "host" if core.host_q else "device"  # where the loop computed Q-values
    summary["red_flags"] = settings_flags + flags.flags
    if run_dir and out and distributed.is_main():
        with write_faults(checkpoints, out):
            write_run_dir(run_dir, out, summary)
    return TrainResult(summary=summary, state=state, config=cfg, settings=settings)
