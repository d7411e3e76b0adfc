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

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxdqn.host.metrics import bootstrap_ci, iqm
from jaxdqn.host.runs import entry_labels, load_curves, read_config, read_settings

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FIGSIZE = (11.0, 4.0)  # inches; at DPI a plot_runs PNG is 1100 x 400 pixels
DPI = 100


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


def png_path(out: str | Path, argument: str) -> Path:
    """``out`` as a path, refused with a ``ValueError`` naming ``argument`` unless it ends in ``.png``."""
    if Path(out).suffix.lower() != ".png":
        raise ValueError(f"{argument}={str(out)!r} must be a .png file")
    return Path(out)


def default_labels(run_dirs: Sequence[Path]) -> list[str]:
    """The directory names; a name several runs share gets its parent's name in front."""
    paths = [Path(d).resolve() for d in run_dirs]
    names = [path.name for path in paths]
    return [path.name if names.count(path.name) == 1 else f"{path.parent.name}/{path.name}" for path in paths]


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
    lines = [
        (line, setting, d)
        for d, label in zip(dirs, labels or default_labels(dirs))
        for line, setting in entry_labels(label, read_settings(d))
    ]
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
    out = png_path(out, "out")
    return save_figure(make_figure(run_dirs, use_iqm=use_iqm, labels=labels), out, DPI)
