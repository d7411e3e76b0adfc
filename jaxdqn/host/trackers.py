"""Trackers: what consumes the training loop's events, in order.

The loop (``jaxdqn.host.loop.training_loop``) yields a ``Progress`` at each log, evaluation and
checkpoint period. A tracker is ``observe(update, rows) -> list[dict]``: ``update`` is the
event, ``rows`` its rows labelled with their member's setting and seed, followed by the rows the
trackers before it added; it returns the rows it adds. ``jaxdqn.host.training.run`` calls a run's
trackers in order at every event: the red-flag checks (whose rows the outputs then write), the
outputs (``metrics.jsonl``, TensorBoard, the progress bar), each member's latest evaluation and
the checkpoints. A fork adds a tracker to that list, and the loop stays as it is. Episode
statistics are kept in the loop's step itself (``finished_episodes``), where an event per env step
would cost the host loop a call per step.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Protocol

from jaxdqn.config import TrainConfig
from jaxdqn.host.checkpoint import RunCheckpoints
from jaxdqn.host.envs import HostEnvs
from jaxdqn.host.loop import Progress
from jaxdqn.host.metrics import JsonlWriter, ProgressBar, TensorBoardWriter
from jaxdqn.host.red_flags import Monitor


class Tracker(Protocol):
    def observe(self, update: Progress, rows: list[dict]) -> list[dict]: ...


class RedFlags:
    """The live red-flag checks (``red_flags.Monitor``): each event's flag rows, kept in ``flags``
    with those of the rows written before a resume (``earlier``)."""

    def __init__(self, monitor: Monitor, earlier: list[dict] | None = None):
        self.monitor, self.flags = monitor, list(earlier or [])

    def observe(self, update: Progress, rows: list[dict]) -> list[dict]:
        flagged = self.monitor.observe(rows, update.reward_stats)
        self.flags += flagged
        return flagged


class LatestEvaluations:
    """Each member's latest evaluation return, by member index (the loop's own rows)."""

    def __init__(self):
        self.by_member: dict[int, float] = {}

    def observe(self, update: Progress, rows: list[dict]) -> list[dict]:
        self.by_member.update({r["seed"]: r["eval_return"] for r in update.rows if "eval_return" in r})
        return []


class CheckpointSaver:
    """A checkpoint at each event that hands over the loop's state (``Progress.checkpoint``), with
    what a resume needs besides the states: the bytes of ``metrics.jsonl`` so far (a resume cuts it
    back to them), the wall time, the envs' state and the sweep's settings."""

    def __init__(
        self, checkpoints: RunCheckpoints, outputs: Outputs, envs: HostEnvs, cfg: TrainConfig, settings, wall_s: float
    ):
        self.checkpoints, self.outputs, self.envs, self.cfg, self.settings = checkpoints, outputs, envs, cfg, settings
        self.wall_s, self.clock = wall_s, time.perf_counter()  # the run's wall time before this process's loop

    def observe(self, update: Progress, rows: list[dict]) -> list[dict]:
        if self.outputs.writer and update.checkpoint:
            meta = {
                "step": update.step,
                "metrics_bytes": self.outputs.writer.tell(),
                "wall_s": self.wall_s + time.perf_counter() - self.clock,
                "envs": self.envs.get_state(),
                "settings": self.settings,
            }
            self.checkpoints.save(update.step, update.state, update.checkpoint, meta, dataclasses.asdict(self.cfg))
        return []


class Outputs:
    """The sinks of a run's rows: ``metrics.jsonl`` (and ``config.json``, ``sweep.json``) in this
    process's folder ``out``, TensorBoard, the progress bar; each optional."""

    def __init__(
        self,
        cfg: TrainConfig,
        out: Path | None,
        settings: list[dict] | None,
        *,
        first_step: int,
        metrics_bytes: int,
        resuming: bool,
        progress: bool,
        num_members: int,
    ):
        self.writer = self.board = self.bar = None
        if out:
            out.mkdir(parents=True, exist_ok=True)
            (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
            if settings is not None:
                (out / "sweep.json").write_text(json.dumps({"settings": settings}, indent=2))
            self.writer = JsonlWriter(out / "metrics.jsonl", truncate_to=metrics_bytes)
            if cfg.tensorboard:
                purge_step = first_step + 1 if resuming else None
                try:
                    self.board = TensorBoardWriter(out / "tensorboard", purge_step=purge_step)
                except BaseException:  # the run's finally sees no Outputs: close what is open
                    self.writer.close()
                    raise
        if progress:
            self.bar = ProgressBar(cfg.total_steps, num_members, initial=first_step)

    def observe(self, update: Progress, rows: list[dict]) -> list[dict]:
        """A tracker's step: write the event's rows."""
        self.write(update.step, rows)
        return []

    def write(self, step: int, rows: list[dict]) -> None:
        for sink in (self.writer, self.board):
            if sink:
                sink.write(rows)
        if self.bar:
            self.bar.update(step, rows)

    def close(self) -> None:
        for closable in (self.bar, self.board, self.writer):
            if closable:
                closable.close()
