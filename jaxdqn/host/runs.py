"""Reading run folders: what ``jaxdqn train --out DIR`` (and ``jaxdqn sweep``, ``jaxdqn tabular``)
wrote, for ``jaxdqn.load_run``, the plots (``jaxdqn.host.plots``) and ``jaxdqn compare``
(``jaxdqn.host.compare``).

A run folder holds ``config.json`` (the resolved config) and ``metrics.jsonl`` (one JSON row per
event, each with ``step``, env steps per seed, and ``seed``; ``eval_return`` rows at the evaluation
steps), both written when the run starts, and ``summary.json`` once it has finished
(``final_eval_return``: the last evaluation of each seed). A sweep's folder adds ``sweep.json`` (its
settings) and ``sweep.csv``; its rows carry ``setting`` too (the setting's index in ``sweep.json``)
and ``seed`` is the seed's index within the setting.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxdqn.config import TabularConfig, TrainConfig, train_config_from_dict
from jaxdqn.host.sweeps import setting_label

if TYPE_CHECKING:
    import pandas

NUM_BINS = 50  # default episodic-return bins over total_steps


def read_config(run_dir: str | Path) -> dict:
    """``run_dir/config.json`` as a dict (empty if the file is missing)."""
    path = Path(run_dir) / "config.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def read_rows(run_dir: str | Path) -> list[dict]:
    """The rows of ``run_dir/metrics.jsonl``, in file order."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise ValueError(f"run directory {str(run_dir)!r} has no metrics.jsonl")
    rows = []
    # every row ends in a newline: text after the last one is a row still being written
    for number, line in enumerate(path.read_text().split("\n")[:-1], 1):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}:{number} is not a JSON row: {error}") from error
    return rows


def read_settings(run_dir: str | Path) -> list[dict] | None:
    """A sweep's settings (``run_dir/sweep.json``: dicts of hyperparameter -> value), ``None``
    for a plain run."""
    path = Path(run_dir) / "sweep.json"
    return json.loads(path.read_text())["settings"] if path.is_file() else None


def entry_labels(label: str, settings: list[dict] | None) -> list[tuple[str, int | None]]:
    """``(label, setting)`` of what a run holds: itself (``setting`` ``None``), or each setting of
    a sweep, labelled ``"label: lr=0.001"`` (``jaxdqn.host.sweeps.setting_label``)."""
    if settings is None:
        return [(label, None)]
    return [(f"{label}: {setting_label(values)}", k) for k, values in enumerate(settings)]


def row_curves(
    rows: list[dict],
    key: str,
    *,
    source: str,
    bin_steps: int | None = None,
    setting: int | None = None,
    total_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed learning curves of ``key`` in metric ``rows`` (see ``load_curves``); ``source``
    names the rows in errors, ``total_steps`` sets the default bins (``None``: the last step)."""
    if bin_steps is not None and bin_steps < 1:
        raise ValueError(f"bin_steps={bin_steps} must be a positive number of env steps")
    groups: dict[tuple[int, int], list[float]] = {}  # (seed, step) -> values
    previous: dict[int, int] = {}  # seed -> step of its last `key` row so far
    for row in rows:
        if key in row and (setting is None or row.get("setting") == setting):
            seed, step = row["seed"], row["step"]
            if previous.get(seed) != step:
                groups[seed, step] = []
            groups[seed, step].append(row[key])
            previous[seed] = step
    if not groups:
        raise ValueError(f"{source}: metrics.jsonl has no {key!r} rows")
    if bin_steps is None:
        total_steps = total_steps or max(step for _, step in groups)
        bin_steps = 1 if key == "eval_return" else math.ceil(total_steps / NUM_BINS)
    bins: dict[tuple[int, int], list[float]] = defaultdict(list)
    for (seed, step), group in groups.items():
        bins[seed, -(-step // bin_steps) * bin_steps] += group
    seeds = {seed: i for i, seed in enumerate(sorted({seed for seed, _ in bins}))}
    steps = {step: i for i, step in enumerate(sorted({step for _, step in bins}))}
    values = np.full((len(seeds), len(steps)), np.nan)
    for (seed, step), group in bins.items():
        values[seeds[seed], steps[step]] = np.mean(group)
    return np.array(list(steps), np.int64), values


def load_curves(
    run_dir: str | Path, key: str, bin_steps: int | None = None, setting: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed learning curves of ``key`` (``"eval_return"``, ``"episodic_return"``, ...) in a run.

    Returns ``steps [T]`` (int, ascending env steps per seed) and ``values [S, T]`` (float, one row
    per seed that has ``key`` rows, in seed order; NaN where a seed has no value in a bin). Rows go
    into bins of ``bin_steps`` env steps named by their end (``k*b - b < step <= k*b`` is bin
    ``k*b``) and are averaged per seed and bin; only bins holding some seed's value are returned.
    ``bin_steps=None``: ``eval_return`` at its own steps (bins of 1), any other key in bins of
    ``ceil(total_steps / 50)`` (``total_steps`` from ``config.json``, else the last step).

    ``setting``: only the rows of that setting of a sweep (rows with ``"setting": setting``).

    Rows appended again (a resumed run) replace the earlier ones: for each seed, a run of
    consecutive ``key`` rows at one step (several envs of a seed can end episodes at one step)
    replaces any earlier run of rows at that step.
    """
    return row_curves(
        read_rows(run_dir),
        key,
        source=f"run directory {str(run_dir)!r}",
        bin_steps=bin_steps,
        setting=setting,
        total_steps=read_config(run_dir).get("total_steps"),
    )


@dataclasses.dataclass(frozen=True)
class Run:
    """A run folder read back (``load_run``)."""

    path: Path
    """The folder."""
    config: TrainConfig | TabularConfig
    """``config.json`` rebuilt: a ``TrainConfig``, or a ``TabularConfig`` for a ``jaxdqn tabular`` run."""
    summary: dict
    """``summary.json`` (``final_eval_return`` per seed, ``sps``, ...); ``{}`` until the run has finished."""
    rows: list[dict]
    """The rows of ``metrics.jsonl`` in file order, each with ``step`` and ``seed`` (and ``setting`` in a sweep)."""
    settings: list[dict] | None
    """A sweep's settings (``sweep.json``; row ``setting`` k is ``settings[k]``), ``None`` for a plain run."""

    def frame(self) -> pandas.DataFrame:
        """The rows as a pandas DataFrame: one row per event, one column per field that any row
        has (NaN where a row lacks it). Needs pandas (the ``pandas`` extra)."""
        try:
            import pandas
        except ImportError as error:
            raise ValueError("Run.frame() needs pandas; pip install -e '.[pandas]' (or pip install pandas)") from error
        return pandas.DataFrame(self.rows)

    def curves(self, key: str, *, setting: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``load_curves`` of this run from its rows read once: ``steps [T]`` and ``values [S, T]``
        of ``key``, binned as there; ``setting``: one setting of a sweep."""
        return row_curves(self.rows, key, source=str(self.path), setting=setting, total_steps=self.config.total_steps)


def load_run(run_dir: str | Path) -> Run:
    """Read the run folder ``run_dir`` (``jaxdqn train --out``, ``jaxdqn sweep``, ``jaxdqn
    tabular``): its config, summary, metric rows and a sweep's settings (``Run``). A missing
    folder, or one without ``config.json`` or ``metrics.jsonl``, is refused with a ``ValueError``
    naming it."""
    path = Path(run_dir)
    if not path.is_dir():
        raise ValueError(f"{str(run_dir)!r} is not a run folder: there is no such directory")
    for name in ("config.json", "metrics.jsonl"):
        if not (path / name).is_file():
            raise ValueError(
                f"{str(run_dir)!r} is not a run folder: it has no {name} "
                "(jaxdqn train --out DIR writes config.json and metrics.jsonl when the run starts)"
            )
    data = read_config(path)
    config = train_config_from_dict(data) if "network" in data else TabularConfig(**data)
    summary_path = path / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    return Run(path=path, config=config, summary=summary, rows=read_rows(path), settings=read_settings(path))
