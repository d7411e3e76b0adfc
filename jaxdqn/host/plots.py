"""Learning curves of training runs: the figure of ``jaxdqn plot DIR [DIR ...] --out FILE.png [--iqm]``.

A run directory is what ``jaxdqn train --out DIR`` writes: ``config.json`` and ``metrics.jsonl``.
``plot_runs`` draws one figure with two panels side by side, both against env steps per seed:
the greedy evaluation return (``eval_return``, at the evaluation steps) and the training episodic
return (``episodic_return``, averaged per seed in bins of env steps). Each run is one line, the
mean over seeds (``use_iqm``: the interquartile mean), in a shaded 95% percentile bootstrap band
of that same statistic across seeds (``jaxdqn.host.metrics``); each step uses the seeds that have a
value there, and a step with fewer than two has no band. The title names the env id(s). A sweep's
folder (``jaxdqn sweep``) draws one line per setting.

matplotlib (the ``plot`` extra) is imported only when a figure is made, and pyplot never: the
figures are plain ``matplotlib.figure.Figure`` objects that ``savefig`` renders with Agg, so
plotting needs no display and leaves the caller's pyplot backend and open figures alone.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxdqn.host.metrics import bootstrap_ci, iqm
from jaxdqn.host.sweeps import setting_label

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FIGSIZE = (11.0, 4.0)  # inches; at DPI a plot_runs PNG is 1100 x 400 pixels
DPI = 100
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
    if bin_steps is not None and bin_steps < 1:
        raise ValueError(f"bin_steps={bin_steps} must be a positive number of env steps")
    groups: dict[tuple[int, int], list[float]] = {}  # (seed, step) -> values
    previous: dict[int, int] = {}  # seed -> step of its last `key` row so far
    for row in read_rows(run_dir):
        if key in row and (setting is None or row.get("setting") == setting):
            seed, step = row["seed"], row["step"]
            if previous.get(seed) != step:
                groups[seed, step] = []
            groups[seed, step].append(row[key])
            previous[seed] = step
    if not groups:
        raise ValueError(f"run directory {str(run_dir)!r}: metrics.jsonl has no {key!r} rows")
    if bin_steps is None:
        total_steps = read_config(run_dir).get("total_steps") or max(step for _, step in groups)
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


def seed_statistic(values: np.ndarray, *, use_iqm: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(center, lo, hi)``, each ``[T]``: the mean (``use_iqm``: IQM) over seeds of ``values [S, T]``
    and its 95% bootstrap CI, each column over its finite values (NaN CI below 2, all NaN at 0)."""
    statistic = iqm if use_iqm else np.mean
    center, lo, hi = (np.full(values.shape[1], np.nan) for _ in range(3))
    # one call per set of columns that have the same seeds finite
    patterns, pattern_of_column = np.unique(np.isfinite(values), axis=1, return_inverse=True)
    for k, seeds in enumerate(patterns.T):
        columns = pattern_of_column == k
        if seeds.any():
            center[columns] = statistic(values[seeds][:, columns], axis=0)
            lo[columns], hi[columns] = bootstrap_ci(values[seeds][:, columns], statistic)
    return center, lo, hi


def plot_curve(ax: Axes, steps: np.ndarray, values: np.ndarray, label: str, *, use_iqm: bool = False) -> None:
    """One run on ``ax``: the ``seed_statistic`` line of ``values [S, T]`` at ``steps [T]`` and its
    band in the line's colour (none if no step has two finite seeds)."""
    center, lo, hi = seed_statistic(values, use_iqm=use_iqm)
    (line,) = ax.plot(steps, center, label=label, marker="o" if len(steps) == 1 else None)  # a lone point shows
    if not np.isnan(lo).all():
        ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.25, linewidth=0)


def new_figure(figsize: tuple[float, float]) -> Figure:
    """An empty figure of ``figsize`` inches with constrained layout (no pyplot)."""
    try:
        from matplotlib.figure import Figure
    except ImportError as error:
        raise ValueError("plotting learning curves needs matplotlib; pip install -e '.[plot]'") from error
    return Figure(figsize=figsize, layout="constrained")


def save_figure(fig: Figure, out: Path, dpi: int) -> Path:
    """Write ``fig`` to ``out`` at ``dpi`` (its size in pixels is the figure size x dpi), making
    the parent folder; returns ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def default_labels(run_dirs: Sequence[Path]) -> list[str]:
    """The directory names; a name several runs share gets its parent's name in front."""
    paths = [Path(d).resolve() for d in run_dirs]
    names = [path.name for path in paths]
    return [path.name if names.count(path.name) == 1 else f"{path.parent.name}/{path.name}" for path in paths]


def run_lines(run_dir: Path, label: str) -> list[tuple[str, int | None, Path]]:
    """``(label, setting, run_dir)`` of each line a run draws: one, or one per setting of a
    sweep (``sweep.json``), labelled with its values."""
    sweep_file = run_dir / "sweep.json"
    if not sweep_file.is_file():
        return [(label, None, run_dir)]
    settings = json.loads(sweep_file.read_text())["settings"]
    return [(f"{label}: {setting_label(values)}", k, run_dir) for k, values in enumerate(settings)]


def make_figure(
    run_dirs: Sequence[str | Path], *, use_iqm: bool = False, labels: Sequence[str] | None = None
) -> Figure:
    """The ``plot_runs`` figure of ``run_dirs`` (see the module docstring), not saved."""
    if isinstance(run_dirs, (str, Path)) or not run_dirs:
        raise ValueError(f"run_dirs={run_dirs!r} must be a non-empty list of run directories")
    dirs = [Path(d) for d in run_dirs]
    for run_dir in dirs:
        if not run_dir.is_dir():
            raise ValueError(f"run_dirs: {str(run_dir)!r} is not a directory")
    if labels is not None and len(labels) != len(dirs):
        raise ValueError(f"labels={list(labels)!r} has {len(labels)} labels for {len(dirs)} run_dirs")
    fig = new_figure(FIGSIZE)
    lines = [line for d, label in zip(dirs, labels or default_labels(dirs)) for line in run_lines(d, label)]
    stat = "IQM" if use_iqm else "mean"
    eval_ax, train_ax = fig.subplots(1, 2)
    for label, setting, run_dir in lines:
        plot_curve(eval_ax, *load_curves(run_dir, "eval_return", setting=setting), label, use_iqm=use_iqm)
        plot_curve(train_ax, *load_curves(run_dir, "episodic_return", setting=setting), label, use_iqm=use_iqm)
    eval_ax.set(xlabel="env steps per seed", ylabel=f"eval return ({stat} over seeds)")
    train_ax.set(xlabel="env steps per seed", ylabel=f"training episodic return ({stat} over seeds)")
    eval_ax.legend()
    env_ids = ", ".join(dict.fromkeys(str(read_config(d).get("env_id", "unknown env")) for d in dirs))
    fig.suptitle(f"{env_ids}: {stat} over seeds, shaded 95% bootstrap CI")
    return fig


def plot_runs(
    run_dirs: Sequence[str | Path], out: str | Path, *, use_iqm: bool = False, labels: Sequence[str] | None = None
) -> Path:
    """Save the learning curves of ``run_dirs`` (see the module docstring) as the PNG ``out``
    (``FIGSIZE`` at ``DPI``: 1100 x 400 pixels), making its folder; returns its path.

    ``labels``: one legend entry per run (default: the directory names). A ``ValueError`` names
    a bad argument before any work, a run without eval or episode rows, or missing matplotlib.
    """
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"out={str(out)!r} must be a .png file")
    return save_figure(make_figure(run_dirs, use_iqm=use_iqm, labels=labels), out, DPI)
