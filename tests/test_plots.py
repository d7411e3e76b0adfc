"""Learning-curve plots (``jaxdqn.host.plots``) of small synthetic run directories."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from PIL import Image

from jaxdqn.host import plots
from jaxdqn.host.metrics import bootstrap_ci, iqm


def write_run(path, rows, config=None, env_id="CartPole-v1", total_steps=1000):
    """A run directory at ``path``: ``metrics.jsonl`` holding ``rows`` and a ``config.json``
    (``config=False``: none)."""
    path.mkdir(parents=True)
    if config is not False:
        config = {"env_id": env_id, "num_seeds": 2, "total_steps": total_steps, **(config or {})}
        (path / "config.json").write_text(json.dumps(config))
    (path / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    return path


def episode(step, seed, ret):
    return {"step": step, "seed": seed, "episodic_return": ret, "episodic_length": 10}


def evaluation(step, seed, ret):
    return {"step": step, "seed": seed, "eval_return": ret, "eval_return_std": 0.0}


def training(step, seed):
    return {"step": step, "seed": seed, "epsilon": 0.5, "loss": 1.0, "q_mean": 2.0, "td_nonfinite": 0}


def learning_run(path, num_seeds=3, env_id="CartPole-v1"):
    """A run of ``num_seeds`` seeds that evaluates every 100 steps and ends episodes every 10."""
    rows = []
    for step in range(10, 1001, 10):
        rows += [episode(step, s, step / 10 + s) for s in range(num_seeds)]
        if step % 100 == 0:
            rows += [training(step, s) for s in range(num_seeds)]
            rows += [evaluation(step, s, step / 5 + 3 * s) for s in range(num_seeds)]
    return write_run(path, rows, {"num_seeds": num_seeds}, env_id=env_id)


def test_load_curves_bins_episodic_returns_per_seed(tmp_path):
    rows = [
        episode(5, 0, 1.0),
        episode(20, 0, 3.0),  # bin 20 is 0 < step <= 20
        training(20, 0),
        episode(25, 1, 10.0),
        episode(30, 0, 5.0),
        episode(38, 1, 20.0),
        evaluation(40, 0, 99.0),
        episode(61, 1, 7.0),
    ]
    run = write_run(tmp_path / "run", rows, total_steps=1000)  # default bins: ceil(1000 / 50) = 20
    steps, values = plots.load_curves(run, "episodic_return")
    assert steps.dtype.kind == "i"
    np.testing.assert_array_equal(steps, [20, 40, 80])
    np.testing.assert_array_equal(values, [[2.0, 5.0, np.nan], [np.nan, 15.0, 7.0]])
    steps, values = plots.load_curves(run, "episodic_return", bin_steps=50)
    np.testing.assert_array_equal(steps, [50, 100])
    np.testing.assert_array_equal(values, [[3.0, np.nan], [15.0, 7.0]])


def test_load_curves_default_bins_follow_the_last_step_without_config(tmp_path):
    run = write_run(tmp_path / "run", [episode(step, 0, step) for step in (1, 2, 99, 100)], config=False)
    steps, values = plots.load_curves(run, "episodic_return")  # bins of ceil(100 / 50) = 2
    np.testing.assert_array_equal(steps, [2, 100])
    np.testing.assert_array_equal(values, [[1.5, 99.5]])


def test_load_curves_eval_returns_at_their_own_steps(tmp_path):
    rows = [evaluation(50, 0, 1.0), evaluation(50, 1, 3.0), evaluation(77, 1, 4.0), evaluation(100, 0, 6.0)]
    rows += [evaluation(100, 1, 8.0), episode(60, 0, 123.0)]
    steps, values = plots.load_curves(write_run(tmp_path / "run", rows), "eval_return")
    np.testing.assert_array_equal(steps, [50, 77, 100])
    np.testing.assert_array_equal(values, [[1.0, np.nan, 6.0], [3.0, 4.0, 8.0]])


def test_load_curves_rows_appended_again_replace_the_earlier_ones(tmp_path):
    rows = [
        episode(10, 0, 1.0),
        episode(10, 0, 3.0),  # two envs of seed 0 end an episode at step 10: both count
        evaluation(10, 0, 50.0),
        episode(20, 0, 100.0),
        evaluation(20, 0, 60.0),
        # a resumed run appends steps 10 and 20 again: they replace the rows above
        episode(10, 0, 5.0),
        evaluation(10, 0, 70.0),
        episode(20, 0, 7.0),
        episode(20, 0, 9.0),
        evaluation(20, 0, 80.0),
    ]
    run = write_run(tmp_path / "run", rows)
    steps, values = plots.load_curves(run, "episodic_return", bin_steps=1)
    np.testing.assert_array_equal(steps, [10, 20])
    np.testing.assert_array_equal(values, [[5.0, 8.0]])
    first = write_run(tmp_path / "first", rows[:5])
    np.testing.assert_array_equal(plots.load_curves(first, "episodic_return", bin_steps=1)[1], [[2.0, 100.0]])
    np.testing.assert_array_equal(plots.load_curves(run, "eval_return")[1], [[70.0, 80.0]])


def test_load_curves_skips_a_row_still_being_written(tmp_path):
    run = write_run(tmp_path / "run", [evaluation(10, 0, 1.0)])
    with open(run / "metrics.jsonl", "a") as file:
        file.write('{"step": 20, "seed": 0, "eval_ret')
    np.testing.assert_array_equal(plots.load_curves(run, "eval_return")[1], [[1.0]])


def test_load_curves_errors_name_the_run(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"'.*empty' has no metrics.jsonl"):
        plots.load_curves(tmp_path / "empty", "eval_return")
    run = write_run(tmp_path / "no-evals", [episode(10, 0, 1.0)])
    with pytest.raises(ValueError, match=r"'.*no-evals': metrics.jsonl has no 'eval_return' rows"):
        plots.load_curves(run, "eval_return")
    with pytest.raises(ValueError, match="bin_steps=0 must be a positive"):
        plots.load_curves(run, "episodic_return", bin_steps=0)
    with open(run / "metrics.jsonl", "a") as file:
        file.write("not json\n")
    with pytest.raises(ValueError, match=r"metrics.jsonl:2 is not a JSON row"):
        plots.load_curves(run, "episodic_return")


@pytest.mark.parametrize("use_iqm", [False, True])
def test_seed_statistic_skips_nan_per_column(use_iqm):
    values = np.array(
        [
            [1.0, 2.0, np.nan, np.nan, 10.0],
            [3.0, np.nan, 4.0, np.nan, 20.0],
            [8.0, 6.0, np.nan, np.nan, 40.0],
            [9.0, 7.0, np.nan, np.nan, 30.0],
        ]
    )
    statistic = iqm if use_iqm else np.mean
    center, lo, hi = plots.seed_statistic(values, use_iqm=use_iqm)
    for column in (0, 1, 4):
        finite = values[:, column][np.isfinite(values[:, column])]
        assert center[column] == pytest.approx(statistic(finite))
        assert (lo[column], hi[column]) == pytest.approx(bootstrap_ci(finite, statistic))
        assert lo[column] <= center[column] <= hi[column]
    assert center[2] == 4.0 and np.isnan(center[3])
    assert np.isnan(lo[2:4]).all() and np.isnan(hi[2:4]).all()
    assert (center[[0, 4]] == ([5.5, 25.0] if use_iqm else [5.25, 25.0])).all()


def test_plot_runs_writes_a_png_of_the_figure_size(tmp_path):
    out = tmp_path / "figures" / "new" / "curves.png"
    path = plots.plot_runs([learning_run(tmp_path / "a"), learning_run(tmp_path / "b")], out)
    assert path == out
    with Image.open(out) as image:
        assert image.format == "PNG"
        assert image.size == (plots.FIGSIZE[0] * plots.DPI, plots.FIGSIZE[1] * plots.DPI) == (1100, 400)


def test_make_figure_draws_a_line_and_band_per_run_and_panel(tmp_path):
    runs = [learning_run(tmp_path / "a"), learning_run(tmp_path / "b", env_id="Acrobot-v1")]
    fig = plots.make_figure(runs)
    eval_ax, train_ax = fig.axes
    assert [text.get_text() for text in eval_ax.get_legend().get_texts()] == ["a", "b"]
    assert eval_ax.get_xlabel() == train_ax.get_xlabel() == "env steps per seed"
    assert eval_ax.get_ylabel() == "eval return (mean over seeds)"
    assert train_ax.get_ylabel() == "training episodic return (mean over seeds)"
    assert fig.get_suptitle().startswith("CartPole-v1, Acrobot-v1: mean over seeds")
    for ax in fig.axes:
        assert len(ax.get_lines()) == len(ax.collections) == 2
        for line, band in zip(ax.get_lines(), ax.collections):
            assert tuple(band.get_facecolor()[0]) == to_rgba(line.get_color(), 0.25)
    steps, values = plots.load_curves(runs[0], "eval_return")
    line = eval_ax.get_lines()[0]
    np.testing.assert_array_equal(line.get_xdata(), steps)
    np.testing.assert_allclose(line.get_ydata(), values.mean(axis=0))


def test_iqm_variant(tmp_path):
    run = learning_run(tmp_path / "a", num_seeds=5)
    fig = plots.make_figure([run], use_iqm=True)
    eval_ax, train_ax = fig.axes
    assert eval_ax.get_ylabel() == "eval return (IQM over seeds)"
    assert train_ax.get_ylabel() == "training episodic return (IQM over seeds)"
    assert "IQM over seeds" in fig.get_suptitle()
    _, values = plots.load_curves(run, "eval_return")
    np.testing.assert_allclose(eval_ax.get_lines()[0].get_ydata(), iqm(values, axis=0))
    assert plots.plot_runs([run], tmp_path / "iqm.png", use_iqm=True).is_file()


def test_single_seed_runs_plot_without_a_band_or_warnings(tmp_path):
    run = learning_run(tmp_path / "solo", num_seeds=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = plots.make_figure([run])
        plots.plot_runs([run], tmp_path / "solo.png")
    for ax in fig.axes:
        assert len(ax.get_lines()) == 1 and len(ax.collections) == 0


def test_labels_default_to_directory_names_made_unique_by_parent(tmp_path):
    runs = [learning_run(tmp_path / "x" / "run"), learning_run(tmp_path / "y" / "run"), learning_run(tmp_path / "z")]
    assert plots.default_labels(runs) == ["x/run", "y/run", "z"]
    fig = plots.make_figure(runs, labels=["one", "two", "three"])
    assert [text.get_text() for text in fig.axes[0].get_legend().get_texts()] == ["one", "two", "three"]


def test_plot_runs_argument_errors_name_the_argument(tmp_path):
    run = learning_run(tmp_path / "a")
    out = tmp_path / "out.png"
    with pytest.raises(ValueError, match=r"run_dirs=\[\] must be a non-empty list"):
        plots.plot_runs([], out)
    with pytest.raises(ValueError, match=r"run_dirs=.* must be a non-empty list"):
        plots.plot_runs(str(run), out)
    with pytest.raises(ValueError, match=r"run_dirs: '.*missing' is not a directory"):
        plots.plot_runs([run, tmp_path / "missing"], out)
    with pytest.raises(ValueError, match=r"out='.*out.svg' must be a .png file"):
        plots.plot_runs([run], tmp_path / "out.svg")
    with pytest.raises(ValueError, match=r"labels=\['a', 'b'\] has 2 labels for 1 run_dirs"):
        plots.plot_runs([run], out, labels=["a", "b"])
    (tmp_path / "not-a-run").mkdir()
    with pytest.raises(ValueError, match=r"'.*not-a-run' has no metrics.jsonl"):
        plots.plot_runs([run, tmp_path / "not-a-run"], out)
    assert not out.exists()


def test_missing_matplotlib_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # makes its import fail
    with pytest.raises(ValueError, match=r"needs matplotlib; pip install -e '\.\[plot\]'"):
        plots.plot_runs([learning_run(tmp_path / "a")], tmp_path / "out.png")


def test_importing_plots_loads_no_matplotlib_and_plotting_no_pyplot(tmp_path):
    run = learning_run(tmp_path / "a")
    code = f"""
import sys
import jaxdqn.host.plots
assert "matplotlib" not in sys.modules
jaxdqn.host.plots.plot_runs([{str(run)!r}], {str(tmp_path / "out.png")!r})
assert "matplotlib" in sys.modules and "matplotlib.pyplot" not in sys.modules
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
