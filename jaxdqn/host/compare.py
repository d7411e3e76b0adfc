"""Comparing methods across seeds: ``jaxdqn compare RUN_OR_SWEEP ... [--metric final|auc]``.

Each run folder is an entry, and so is each setting of a sweep's folder. Every entry gets one
score per seed from its ``eval_return`` rows (``[S, T]``: seeds x evaluation steps):

- ``final``: the seed's last evaluation, ``x_s = R[s, T-1]`` (``summary.json``'s
  ``final_eval_return``);
- ``auc``: the area under the seed's eval curve per env step, the trapezoid rule from the first
  evaluation step ``t_1`` to the last ``t_T`` divided by ``t_T - t_1``
  (``jaxdqn.host.metrics.area_under_curve``): the curve's mean height, higher for a seed that
  learns sooner; with evaluations every ``e`` steps, ``x_s = (sum_t R[s, t] - (R[s, 1] + R[s, T]) / 2)
  / (T - 1)``. The benchmarks' AUC columns (``benchmarks/RESULTS.md``) are the same.

Over the ``S`` scores of an entry (following Agarwal et al. 2021, "Deep Reinforcement Learning at
the Edge of the Statistical Precipice", and their library rliable, for one task):

- the mean and the interquartile mean, ``IQM = mean of x_(k+1) .. x_(S-k)`` with ``k = floor(S/4)``
  (the middle 50% of the sorted scores; ``jaxdqn.host.metrics.iqm``);
- a 95% stratified bootstrap interval of the IQM: the 2.5 and 97.5 percentiles of the IQM over
  ``reps`` resamples of the entry's seeds, drawn with replacement (each entry is one task, the
  only stratum: rliable's ``get_interval_estimates``);
- from the second entry on, the probability that it improves on the first,
  ``P(X > Y) = (1 / (S_X S_Y)) sum_ij ([x_i > y_j] + [x_i = y_j] / 2)`` over its seeds ``x`` and the
  first entry's ``y`` (rliable's ``probability_of_improvement``), with a 95% bootstrap interval
  resampling both entries' seeds independently (rliable's ``StratifiedIndependentBootstrap``).

An interval needs 2 seeds (``None`` with one). rliable itself is not a dependency: its own
requirements (arch < 8, seaborn, pandas) are more than a base install has, so the statistics are
scipy's and numpy's (``jaxdqn.host.metrics``), tested against rliable's on the same scores
(``tests/test_compare.py``).

Entries of different envs or different evaluation steps are refused, naming both, before any
statistics.

Runs that hold parts of one run's seeds (``jaxdqn train --first-seed``: seeds added later, or one
run's seeds trained as separate runs) make one entry when given joined by ``+``
(``runs/dqn-0-3+runs/dqn-4-7``): their seeds together, in seed order. They must share their
config but for the seeds and where they were written, and hold no seed twice.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxdqn.config import config_differences
from jaxdqn.host import plots
from jaxdqn.host.metrics import area_under_curve, bootstrap_ci, iqm, probability_of_improvement
from jaxdqn.host.runs import entry_labels, load_run

METRICS = ("final", "auc")
METRIC_NAMES = {"final": "final eval return", "auc": "area under the eval curve per env step"}
LEVEL = 0.95
DEFAULT_REPS = 2000


@dataclasses.dataclass(frozen=True)
class Entry:
    """One compared entry: a run, or one setting of a sweep."""

    label: str
    run_dir: Path  # pooled runs: their folders joined by ``POOL``
    setting: int | None  # the setting's index in a sweep, None for a plain run
    params: dict | None  # the sweep setting's values
    env_id: str
    steps: np.ndarray  # [T] the evaluation steps
    returns: np.ndarray  # [S, T] eval return per seed and evaluation step


POOL = "+"  # joins the run folders of one entry: ``jaxdqn compare runs/a+runs/b``
# config fields in which runs pooled into one entry may differ: their seeds, and where and how
# often they saved
POOL_FREE = ("num_seeds", "first_seed", "out", "checkpoint_every", "checkpoint_keep", "tensorboard")


def read_entries(run_dir: Path, label: str) -> list[Entry]:
    """The entries of one run folder (one per setting of a sweep), with their eval curves; a
    folder that is not a run, has no eval rows or misses a seed's evaluation is refused."""
    return run_entries(load_run(run_dir), label)


def read_pooled(run_dirs: Sequence[Path], label: str) -> list[Entry]:
    """The entries of runs holding parts of one run's seeds (``--first-seed``), each setting's
    seeds pooled in seed order. Runs whose configs differ beyond ``POOL_FREE``, whose sweep
    settings differ, or that hold a seed twice are refused, naming the runs and the difference."""
    runs = sorted((load_run(d) for d in run_dirs), key=lambda run: getattr(run.config, "first_seed", 0))
    first, held = runs[0], set[int]()
    for run in runs:
        differ = config_differences(pooled_config(first), pooled_config(run))
        if differ or run.settings != first.settings:
            raise ValueError(
                f"{first.path} and {run.path} differ in {', '.join(differ) or 'their sweep settings'}: pool only runs "
                f"of one config, which may differ in {', '.join(POOL_FREE)}"
            )
        start = getattr(run.config, "first_seed", 0)
        seeds = set(range(start, start + run.config.num_seeds))
        if held & seeds:
            raise ValueError(f"{run.path} holds seed {min(held & seeds)} again: pool runs of distinct seeds")
        held |= seeds
    parts = [run_entries(run, label) for run in runs]
    for run, entries in zip(runs[1:], parts[1:]):
        if not np.array_equal(entries[0].steps, parts[0][0].steps):
            raise ValueError(
                f"{first.path} evaluates at {describe_steps(parts[0][0].steps)}, {run.path} at "
                f"{describe_steps(entries[0].steps)}: pool finished runs (is one still being written?)"
            )
    run_dir = Path(POOL.join(str(run.path) for run in runs))
    return [
        dataclasses.replace(entries[0], run_dir=run_dir, returns=np.concatenate([entry.returns for entry in entries]))
        for entries in zip(*parts)
    ]


def pooled_config(run) -> dict:
    """A run's config as a dict, less ``POOL_FREE``."""
    return {key: value for key, value in dataclasses.asdict(run.config).items() if key not in POOL_FREE}


def run_entries(run, label: str) -> list[Entry]:
    """``read_entries`` of a loaded run (``jaxdqn.host.runs.Run``)."""
    run_dir = run.path
    entries = []
    for entry_label, setting in entry_labels(label, run.settings):
        steps, returns = run.curves("eval_return", setting=setting)
        missing = np.argwhere(np.isnan(returns))
        if len(missing):
            seed, step = missing[0]
            raise ValueError(
                f"{entry_label}: seed {seed} has no eval_return at step {steps[step]} (is the run still being written?)"
            )
        params = None if setting is None or run.settings is None else run.settings[setting]
        entries.append(Entry(entry_label, Path(run_dir), setting, params, run.config.env_id, steps, returns))
    return entries


def describe_steps(steps: np.ndarray) -> str:
    """``"steps 2000, 4000, ..., 20000 (10 evaluations)"``-style text of evaluation ``steps [T]``."""
    shown = [f"{s}" for s in steps] if len(steps) <= 3 else [f"{steps[0]}", f"{steps[1]}", "...", f"{steps[-1]}"]
    return f"steps {', '.join(shown)} ({len(steps)} evaluation{'s' if len(steps) != 1 else ''})"


def check_comparable(entries: Sequence[Entry]) -> None:
    """Refuse entries of another env, or evaluated at other steps, than the first, naming both."""
    first = entries[0]
    for entry in entries[1:]:
        if entry.env_id != first.env_id:
            raise ValueError(
                f"{first.run_dir} evaluates {first.env_id}, {entry.run_dir} {entry.env_id}: compare runs of one env"
            )
        if not np.array_equal(entry.steps, first.steps):
            raise ValueError(
                f"{first.label} evaluates at {describe_steps(first.steps)}, {entry.label} at "
                f"{describe_steps(entry.steps)}: compare runs with one evaluation schedule "
                "(the same --total-steps and --loop.eval-every)"
            )


def seed_scores(entry: Entry, metric: str) -> np.ndarray:
    """``[S]`` scores of the entry's eval returns ``[S, T]``: ``final`` the last column, ``auc`` the
    area under each seed's curve per env step (see the module docstring)."""
    return entry.returns[:, -1] if metric == "final" else area_under_curve(entry.steps, entry.returns)


def interval(lo: float, hi: float) -> list[float] | None:
    """``[lo, hi]``, or ``None`` for the NaN interval of fewer than 2 seeds."""
    return None if np.isnan(lo) else [lo, hi]


def entry_statistics(scores: np.ndarray, first: np.ndarray | None, reps: int, seed: int) -> dict:
    """Mean, IQM and its bootstrap interval of ``scores [S]``; with the first entry's scores
    ``first [S_1]``, also ``P(X > Y)`` of ``scores`` over ``first`` and its bootstrap interval."""
    stats = {
        "num_seeds": len(scores),
        "scores": scores.tolist(),
        "mean": float(scores.mean()),
        "iqm": float(iqm(scores)),
        "iqm_ci95": interval(*bootstrap_ci(scores, iqm, LEVEL, reps, seed)),
        "p_improvement": None,
        "p_improvement_ci95": None,
    }
    if first is not None:
        stats["p_improvement"] = float(probability_of_improvement(scores, first))
        bounds = bootstrap_ci(scores, probability_of_improvement, LEVEL, reps, seed, others=(first,))
        stats["p_improvement_ci95"] = interval(*bounds)
    return stats


def pool_parts(run_dir: str | Path) -> list[Path]:
    """The run folders of one entry: ``"runs/a+runs/b"`` (a string, not itself a folder) is two."""
    if isinstance(run_dir, str) and POOL in run_dir and not Path(run_dir).is_dir():
        return [Path(part) for part in run_dir.split(POOL)]
    return [Path(run_dir)]


def check_arguments(run_dirs, metric: str, reps: int, seed: int, plot) -> None:
    """Refuse a bad argument of ``compare``, naming it, its value and what is allowed."""
    if isinstance(run_dirs, (str, Path)) or not run_dirs:
        raise ValueError(f"run_dirs={run_dirs!r} must be a non-empty list of run folders")
    if metric not in METRICS:
        raise ValueError(f"metric={metric!r} is unknown: choose one of {', '.join(METRICS)}")
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ValueError(f"reps={reps!r} is invalid: the bootstrap needs a whole number of resamples >= 1")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed={seed!r} is invalid: the bootstrap's seed is a whole number")
    if plot is not None:
        plots.png_path(plot, "plot")


def compare(
    run_dirs: Sequence[str | Path],
    *,
    metric: str = "final",
    reps: int = DEFAULT_REPS,
    seed: int = 0,
    plot: str | Path | None = None,
) -> dict:
    """Compare the runs (and sweep settings) in ``run_dirs`` over their seeds (see the module
    docstring); ``jaxdqn compare``'s result as one JSON-ready dict: ``env_id``, ``metric``,
    ``eval_steps``, ``level``, ``reps``, ``seed`` and ``entries``, one dict per entry in order
    (``label``, ``run_dir``, ``setting``, ``params``, ``num_seeds``, ``scores``, ``mean``, ``iqm``,
    ``iqm_ci95``, ``p_improvement`` and ``p_improvement_ci95``, the last two ``None`` for the first).

    ``reps``: bootstrap resamples; ``seed`` seeds them, so a result repeats exactly. ``plot``:
    also write the figure of ``plot_comparison`` to this PNG (``plot`` in the result; matplotlib,
    the ``plot`` extra). A ``ValueError`` names a bad argument before reading any run.
    """
    check_arguments(run_dirs, metric, reps, seed, plot)
    pools = [pool_parts(d) for d in run_dirs]
    labels = plots.default_labels([parts[0] for parts in pools])
    entries = []
    for parts, label in zip(pools, labels):
        if len(parts) == 1:
            entries += read_entries(parts[0], label)
        else:
            entries += read_pooled(parts, POOL.join([label, *plots.default_labels(parts)[1:]]))
    check_comparable(entries)
    first = seed_scores(entries[0], metric)
    rows = []
    for k, entry in enumerate(entries):
        scores = seed_scores(entry, metric)
        where = {"label": entry.label, "run_dir": str(entry.run_dir), "setting": entry.setting, "params": entry.params}
        rows.append({**where, **entry_statistics(scores, first if k else None, reps, seed)})
    result = {
        "env_id": entries[0].env_id,
        "metric": metric,
        "eval_steps": entries[0].steps.tolist(),
        "level": LEVEL,
        "reps": reps,
        "seed": seed,
        "entries": rows,
    }
    if plot is not None:
        result["plot"] = str(plot_comparison(entries, result, plot))
    return result


def metric_text(result: dict) -> str:
    """What the scores of ``result`` are, in words."""
    steps = np.asarray(result["eval_steps"])
    if result["metric"] == "final":
        return f"final eval return per seed: its evaluation at step {steps[-1]}"
    return f"area under the eval curve per seed, per env step: trapezoids over {describe_steps(steps)}"


def span(ci: list[float] | None) -> str:
    """``"[lo, hi]"`` of an interval, ``"-"`` without one."""
    return "-" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    """Lines of a text table: the first column left-aligned, the others right-aligned."""
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    aligned = [
        [row[0].ljust(widths[0]), *(cell.rjust(width) for cell, width in zip(row[1:], widths[1:]))]
        for row in [header, *rows]
    ]
    return ["  ".join(row) for row in aligned]


def report(result: dict) -> str:
    """The text ``jaxdqn compare`` prints for a ``compare`` result: what was scored, then one row
    per entry (seeds, mean, IQM and its interval, P(X > Y) over the first entry and its interval)."""
    entries = result["entries"]
    level = f"{result['level']:.0%}"
    header = ["entry", "seeds", "mean", "IQM", f"IQM {level} CI", "P(X > Y)", f"P {level} CI"]
    rows = [
        [
            e["label"],
            str(e["num_seeds"]),
            f"{e['mean']:.2f}",
            f"{e['iqm']:.2f}",
            span(e["iqm_ci95"]),
            "-" if e["p_improvement"] is None else f"{e['p_improvement']:.2f}",
            span(e["p_improvement_ci95"]),
        ]
        for e in entries
    ]
    lines = [
        f"{result['env_id']}: {metric_text(result)}",
        f"IQM: the mean of the middle 50% of seeds; {level} stratified bootstrap CIs over seeds "
        f"({result['reps']} resamples, seed {result['seed']})",
        f"P(X > Y): the share of seed pairs in which the entry (X) beats the first, {entries[0]['label']} (Y), "
        "ties 1/2",
        "",
        *table(header, rows),
    ]
    if "plot" in result:
        lines.append(f"wrote {result['plot']}")
    return "\n".join(lines)


def plot_comparison(entries: Sequence[Entry], result: dict, out: str | Path) -> Path:
    """Save a PNG of two panels to ``out``: the eval curves of ``entries`` (mean over seeds in a 95%
    bootstrap band, ``jaxdqn.host.plots.plot_curve``) and, in the same colours, the IQM of each
    entry's scores with its interval from ``result`` (``compare``'s). Needs matplotlib."""
    fig = plots.new_figure(plots.FIGSIZE)
    curve_ax, iqm_ax = fig.subplots(1, 2)
    for entry in entries:
        plots.plot_curve(curve_ax, entry.steps, entry.returns, entry.label)
    colors = [line.get_color() for line in curve_ax.get_lines()]
    for k, (row, color) in enumerate(zip(result["entries"], colors)):
        if row["iqm_ci95"] is not None:
            iqm_ax.plot(row["iqm_ci95"], [k, k], color=color, linewidth=8, alpha=0.4, solid_capstyle="butt")
        iqm_ax.plot([row["iqm"]], [k], "o", color=color)
    iqm_ax.set_yticks(range(len(entries)), [row["label"] for row in result["entries"]])
    iqm_ax.set_ylim(len(entries) - 0.5, -0.5)  # the first entry on top
    curve_ax.set(xlabel="env steps per seed", ylabel="eval return (mean over seeds)")
    iqm_ax.set(xlabel=f"IQM over seeds of the {METRIC_NAMES[result['metric']]} ({result['level']:.0%} CI)")
    curve_ax.legend()
    fig.suptitle(f"{result['env_id']}: shaded 95% bootstrap CI over seeds")
    return plots.save_figure(fig, plots.png_path(out, "plot"), plots.DPI)
