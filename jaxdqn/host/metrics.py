"""Host-side metric output: JSONL rows, TensorBoard scalars, statistics over seeds and the
progress bar.

Statistics follow Agarwal et al. (2021, "Deep RL at the edge of the statistical precipice"):
the interquartile mean (IQM, ``scipy.stats.trim_mean`` with 25% cut at each end) and percentile
bootstrap confidence intervals (``scipy.stats.bootstrap``) over seeds.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.stats


class JsonlWriter:
    """Append one JSON object per line to ``path`` (flushed per batch of rows).

    ``truncate_to``: cut the file to that many bytes first (0: a fresh run; a resumed run drops
    the rows written after its checkpoint, then appends). ``tell()`` is the file's size in bytes.
    """

    def __init__(self, path: Path, truncate_to: int | None = None):
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - open across writes, closed by close()
        if truncate_to is not None:
            self.file.truncate(truncate_to)

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            self.file.write(json.dumps(row) + "\n")
        self.file.flush()

    def tell(self) -> int:
        return self.file.tell()

    def close(self) -> None:
        self.file.close()


class TensorBoardWriter:
    """TensorBoard scalars of the metric rows: tag ``NAME/seed_S`` (``NAME/setting_K/seed_S`` in
    a sweep) for every numeric field but ``step``, ``seed`` and ``setting``, at the row's env step.

    ``purge_step``: on resume, TensorBoard drops the events an earlier, killed process wrote at
    or after it (they are written again). Needs ``tensorboardX`` (the ``tensorboard`` extra).
    """

    def __init__(self, logdir: Path, purge_step: int | None = None):
        self.writer = tensorboard_writer_class()(str(logdir), purge_step=purge_step)

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            member = f"setting_{row['setting']}/seed_{row['seed']}" if "setting" in row else f"seed_{row['seed']}"
            for name, value in row.items():
                if name not in ("step", "seed", "setting") and isinstance(value, (int, float)):
                    self.writer.add_scalar(f"{name}/{member}", value, row["step"])
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def tensorboard_writer_class():
    """``tensorboardX.SummaryWriter``, or a ``ValueError`` saying how to install it."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError as error:
        raise ValueError(
            "tensorboard=True needs the tensorboardX package, which is not installed; "
            "pip install -e '.[tensorboard]' (or pip install tensorboardX)."
        ) from error
    return SummaryWriter


def iqm(values, axis: int | None = None):
    """Interquartile mean: the mean of the middle 50% of the values, after cutting
    ``floor(N / 4)`` of the ``N`` values at each end (``scipy.stats.trim_mean(x, 0.25)``; rliable's
    ``aggregate_iqm`` on one task). Over ``axis`` (``None``: all values)."""
    return scipy.stats.trim_mean(np.asarray(values, np.float64), 0.25, axis=axis)


def probability_of_improvement(x, y, axis: int = -1):
    """``P(X > Y) + P(X = Y) / 2`` for ``X`` drawn from ``x [..., N]`` and ``Y`` from ``y [..., M]``
    along ``axis``: the share of the ``N * M`` pairs ``(x_i, y_j)`` with ``x_i > y_j``, ties counting
    1/2, i.e. the Mann-Whitney ``U`` of ``x`` over ``y`` divided by ``N * M`` (rliable's
    ``probability_of_improvement`` on one task). 1: every ``x`` beats every ``y``; 0.5: no
    difference in rank. The leading axes broadcast; returns their shape."""
    x = np.moveaxis(np.asarray(x, np.float64), axis, -1)[..., :, None]
    y = np.moveaxis(np.asarray(y, np.float64), axis, -1)[..., None, :]
    return ((x > y) + 0.5 * (x == y)).mean(axis=(-2, -1))


def area_under_curve(steps, values):
    """``[S]`` per-seed area under the curves ``values [S, T]`` at the ascending ``steps [T]``, per
    env step: the trapezoid rule over the span, ``(1 / (t_T - t_1)) sum_k (t_(k+1) - t_k)
    (v_k + v_(k+1)) / 2``, the curve's mean height from its first point to its last (a mean return
    over the run: higher is learning sooner). With evaluations every ``e`` steps this is
    ``(sum_k v_k - (v_1 + v_T) / 2) / (T - 1)``; with one evaluation, its value."""
    steps, values = np.asarray(steps, np.float64), np.asarray(values, np.float64)
    if len(steps) == 1:
        return values[:, 0]
    return np.trapezoid(values, steps, axis=1) / (steps[-1] - steps[0])


def bootstrap_ci(
    values, statistic=np.mean, level: float = 0.95, resamples: int = 2000, seed: int = 0, *, others: tuple = ()
):
    """Percentile bootstrap confidence interval ``(lo, hi)`` of ``statistic(x, axis=0)`` over
    ``values [N, ...]`` (vectorised over the trailing axes); NaN where ``N < 2``.

    ``lo`` and ``hi`` are the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles (linear
    interpolation) of the statistic over ``resamples`` resamples of the ``N`` values, drawn with
    replacement; ``seed`` seeds the draws (``scipy.stats.bootstrap``). ``others``: more samples
    ``[N_k, ...]``, each resampled independently of ``values`` and of each other, for a statistic
    of several samples, ``statistic(x, *others, axis=0)`` (``probability_of_improvement``): rliable's
    ``StratifiedIndependentBootstrap`` with one task. NaN where any sample has fewer than 2.

    ``statistic`` must take ``axis`` (``np.mean``, ``iqm``, ...).
    """
    samples = [np.asarray(sample, np.float64) for sample in (values, *others)]
    x = samples[0]
    if min(sample.shape[0] for sample in samples) < 2:
        nan = np.full(x.shape[1:], np.nan)
        return (float(nan), float(nan)) if nan.ndim == 0 else (nan, nan)
    ci = scipy.stats.bootstrap(
        samples,
        statistic,
        n_resamples=resamples,
        confidence_level=level,
        method="percentile",
        vectorized=True,
        axis=0,
        rng=seed,
    ).confidence_interval
    if x.ndim == 1:
        return float(ci.low), float(ci.high)
    return ci.low, ci.high


def summarize(values) -> dict:
    """Mean, std (ddof 0), IQM and the 95% bootstrap CI of the mean of per-seed ``values [S]``
    (``ci95`` is ``None`` for a single seed)."""
    x = np.asarray(values, np.float64)
    lo, hi = bootstrap_ci(x)
    return {
        "mean": float(x.mean()),
        "std": float(x.std()),
        "iqm": float(iqm(x)),
        "ci95": None if np.isnan(lo) else [lo, hi],
    }


class ProgressBar:
    """A tqdm bar over env steps per seed, with SPS over all seeds, ETA and recent returns.

    SPS is what ``summary.json``'s ``sps`` is: the env steps of all ``num_seeds`` members
    (seeds, or settings x seeds) since the bar started (a resumed run's from its first step), per
    second of ``clock``. tqdm's own rate is not used: a bar on a file (stderr redirected) does not
    update it."""

    def __init__(self, total_steps: int, num_seeds: int, initial: int = 0, stream=sys.stderr, clock=time.perf_counter):
        from tqdm import tqdm

        self.num_seeds, self.first, self.last, self.stream = num_seeds, initial, initial, stream
        self.recent: list[float] = []
        self.bar = tqdm(total=total_steps, initial=initial, unit="step", file=stream, dynamic_ncols=True)
        self.clock = clock
        self.started = clock()

    def sps(self, step: int) -> float:
        """Member env steps per second from the bar's start to ``step``."""
        elapsed = self.clock() - self.started
        return (step - self.first) * self.num_seeds / elapsed if elapsed > 0 else 0.0

    def update(self, step: int, rows: list[dict]) -> None:
        for row in rows:
            if "red_flag" in row:  # a line above the bar
                from jaxdqn.host.red_flags import describe

                self.bar.write(describe(row), file=self.stream)
        returns = [r["episodic_return"] for r in rows if "episodic_return" in r]
        self.recent = (self.recent + returns)[-10 * self.num_seeds :]
        evals = [r["eval_return"] for r in rows if "eval_return" in r]
        postfix = {"SPS": f"{self.sps(step):,.0f}"}
        if self.recent:
            postfix["return"] = f"{np.mean(self.recent):.1f}"
        if evals:
            postfix["eval"] = f"{np.mean(evals):.1f}"
        self.bar.set_postfix(postfix, refresh=False)
        self.bar.update(step - self.last)
        self.last = step

    def close(self) -> None:
        self.bar.close()


def evaluation_result(run_dir, env_id: str, step: int, episodes: int, epsilon: float, seed: int, returns) -> dict:
    """``jaxdqn eval``'s result for ``returns [S, episodes]``: the settings, the returns, each
    seed's mean and std and the statistics over the seeds' means (``summarize``)."""
    returns = np.asarray(returns)
    return {
        "run_dir": str(run_dir),
        "env_id": env_id,
        "step": step,
        "episodes": episodes,
        "epsilon": epsilon,
        "seed": seed,
        "returns": returns.tolist(),
        "per_seed": [{"mean": float(r.mean()), "std": float(r.std())} for r in returns],
        "over_seeds": summarize(returns.mean(axis=1)),
    }
