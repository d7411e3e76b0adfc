"""``jaxdqn doctor RUN_DIR``: the red flags of a finished or running run, from its files.

The settings flags are checked again from ``config.json`` (and ``sweep.json``), so a run needs
no new version to be checked; the live flags are the ``red_flag`` rows the run wrote to
``metrics.jsonl`` (``jaxdqn.host.red_flags.Monitor``). The report keeps the checklist's order,
and lists each flag's evidence per member with what to try.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np

from jaxdqn.config import TrainConfig, train_config_from_dict
from jaxdqn.host.envs import frame_stack_of, host_obs_dtype, make_env, registered_id
from jaxdqn.host.red_flags import CHECKLIST, FLAGS, run_settings_flags
from jaxdqn.host.runs import read_rows


class Diagnosis(NamedTuple):
    run_dir: Path
    env_id: str
    step: int  # the latest step the run's rows reached
    total_steps: int
    flags: list[dict]  # red-flag rows, settings first
    notes: list[str]  # checks that could not be made, and why


def observation_of(cfg: TrainConfig) -> tuple[tuple[int, ...], type, int] | None:
    """The shape, host dtype and frame stack of the observations of ``cfg``'s env (``None``
    where the env cannot be built here)."""
    env_id = cfg.env_id
    try:
        env = make_env(env_id, env_cfg=cfg.env)
    except (ValueError, gym.error.Error, ImportError):
        return None
    try:
        space = env.observation_space
        return tuple(space.shape or ()), host_obs_dtype(space), frame_stack_of(registered_id(env_id))
    finally:
        env.close()


def diagnose(run_dir) -> Diagnosis:
    """Read the run in ``run_dir`` (``jaxdqn train --out``) and collect its red flags."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.exists():
        raise ValueError(f"run_dir={str(run_dir)!r} holds no config.json: not a folder written by jaxdqn train --out.")
    data = json.loads(config_path.read_text())
    if "network" not in data:
        raise ValueError(f"run_dir={str(run_dir)!r} is a tabular run: jaxdqn doctor checks DQN runs.")
    cfg = train_config_from_dict(data)
    sweep_path = run_dir / "sweep.json"
    settings = json.loads(sweep_path.read_text())["settings"] if sweep_path.exists() else None
    notes = []
    observed = observation_of(cfg)
    if observed is None:
        notes.append(f"{cfg.env_id} could not be built here, so the single-frame check was skipped")
        observed = ((), np.float32, 1)
    flags = run_settings_flags(cfg, settings, *observed)
    rows = read_rows(run_dir) if (run_dir / "metrics.jsonl").exists() else []
    flags += [row for row in rows if "red_flag" in row]
    step = max((row["step"] for row in rows), default=0)
    return Diagnosis(run_dir, cfg.env_id, step, cfg.total_steps, flags, notes)


def report(diagnosis: Diagnosis) -> str:
    """The text ``jaxdqn doctor`` prints: each flag, in the checklist's order, with why it
    matters, its evidence per member and what to try."""
    d = diagnosis
    lines = [f"{d.run_dir}: {d.env_id}, step {d.step:,} of {d.total_steps:,}"]
    order = {flag.name: i for i, flag in enumerate(CHECKLIST)}
    names = sorted({row["red_flag"] for row in d.flags}, key=lambda name: order.get(name, len(order)))
    if not names:
        lines.append("no red flags.")
    for i, name in enumerate(names, 1):
        flag = FLAGS.get(name)
        rows = [row for row in d.flags if row["red_flag"] == name]
        lines.append("")
        lines.append(f"{i}. {name}: {flag.what if flag else name}")
        if flag:
            lines.append(f"   why: {flag.why}")
        for row in sorted(rows, key=lambda r: (r.get("setting", -1), r.get("seed", -1), r["step"])):
            who = ", ".join(f"{key} {row[key]}" for key in ("setting", "seed") if key in row) or "settings"
            where = f"{who}, step {row['step']:,}" if "seed" in row else who
            lines.append(f"   - {where}: {row['evidence']}")
        lines.append(f"   try: {rows[0]['fix']}")
    lines.extend(f"note: {note}" for note in d.notes)
    return "\n".join(lines)
