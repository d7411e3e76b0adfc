"""``jaxdqn compare`` (``jaxdqn.host.compare``), its statistics (``jaxdqn.host.metrics``: the IQM,
the percentile bootstrap interval, the probability of improvement) and ``jaxdqn.load_run``
(``jaxdqn.host.runs``), which it reads runs with.

The statistics are checked by hand and by enumerating every bootstrap resample of tiny cases;
against rliable itself where it imports (``test_the_statistics_agree_with_rliable``): rliable is
no test dependency, since its arch < 8 fails to import under pandas 3."""

import dataclasses
import itertools
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import scipy.stats
from envs_for_tests import counting_config, register
from PIL import Image

import jaxdqn
from jaxdqn import cli
from jaxdqn.config import LoopConfig, OptimizerConfig, TabularConfig, TrainConfig
from jaxdqn.host import compare as compare_lib
from jaxdqn.host.metrics import area_under_curve, bootstrap_ci, iqm, probability_of_improvement
from jaxdqn.host.runs import load_run

LOOP = LoopConfig(learning_starts=32, train_freq=4, log_every=100, eval_every=100, eval_episodes=2)


# --- the statistics ---


def test_iqm_is_the_mean_of_the_middle_half():
    values = [7.0, 100.0, 1.0, 5.0, 3.0, -50.0, 4.0, 6.0]  # sorted: -50 1 | 3 4 5 6 | 7 100
    assert iqm(values) == pytest.approx((3 + 4 + 5 + 6) / 4)
    assert iqm([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]], axis=0) == pytest.approx([4.0, 5.0])
    assert iqm([2.0, 9.0, 4.0]) == pytest.approx(5.0)  # floor(3 / 4) = 0 cut: the mean of 3 seeds


def test_probability_of_improvement_counts_pairs_with_ties_as_half():
    x, y = [1.0, 2.0, 3.0], [2.0, 2.0, 4.0]
    # x=1 beats none; x=2 ties two 2s (1/2 each); x=3 beats two 2s: (0 + 1 + 2) / 9
    assert probability_of_improvement(x, y) == pytest.approx(3 / 9)
    assert probability_of_improvement(y, x) == pytest.approx(6 / 9)  # P(X > Y) + P(Y > X) = 1
    assert probability_of_improvement(x, x) == 0.5
    assert probability_of_improvement([5.0, 6.0], [1.0, 2.0, 3.0]) == 1.0
    u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
    assert probability_of_improvement(x, y) == pytest.approx(u / 9)  # the U statistic, as rliable computes it
    batched = probability_of_improvement(np.array([x, y]), np.array([y, x]))  # leading axes broadcast
    assert batched == pytest.approx([3 / 9, 6 / 9])


def test_area_under_curve_is_trapezoids_per_env_step():
    steps, values = np.array([0, 100, 300]), np.array([[0.0, 10.0, 10.0], [4.0, 4.0, 4.0]])
    # seed 0: (100 * (0 + 10) / 2 + 200 * (10 + 10) / 2) / 300 = 2500 / 300
    assert area_under_curve(steps, values) == pytest.approx([2500 / 300, 4.0])
    assert area_under_curve([500], [[7.0], [3.0]]).tolist() == [7.0, 3.0]  # one evaluation: its value


def exact_percentiles(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the distribution of ``values``
    (equally likely), each asserted to lie inside an atom by 0.004 or more of probability, so that
    a percentile bootstrap of 50000 resamples lands on it (its quantile's standard error there is
    under 0.001)."""
    atoms, counts = np.unique(values, return_counts=True)
    cdf = np.cumsum(counts) / len(values)
    bounds = []
    for q in ((1 - level) / 2, (1 + level) / 2):
        k = int(np.searchsorted(cdf, q))
        below = cdf[k - 1] if k else 0.0
        assert below < q - 0.004 and cdf[k] > q + 0.004, "pick scores whose quantiles are inside atoms"
        bounds.append(float(atoms[k]))
    return bounds[0], bounds[1]


def test_the_iqm_interval_is_the_percentiles_of_every_resample():
    """5 seeds: all 5^5 = 3125 resamples (ordered draws with replacement) are equally likely;
    the percentile bootstrap converges to the 2.5% and 97.5% quantiles of their IQMs."""
    x = np.array([0.0, 1.0, 3.0, 7.0, 20.0])
    resamples = np.array([x[list(draw)] for draw in itertools.product(range(5), repeat=5)])
    lo, hi = exact_percentiles(iqm(resamples, axis=1))
    assert (lo, hi) == (pytest.approx(1 / 3), pytest.approx(47 / 3))  # (0 + 0 + 1) / 3, (7 + 20 + 20) / 3
    assert bootstrap_ci(x, iqm, resamples=50_000, seed=0) == (pytest.approx(lo), pytest.approx(hi))


def test_the_improvement_interval_resamples_both_entries_independently():
    """4 seeds each: all 256 x 256 pairs of resamples are equally likely (rliable's
    StratifiedIndependentBootstrap)."""
    x, y = np.array([0.0, 1.0, 3.0, 6.0]), np.array([0.0, 2.0, 4.0, 5.0])
    assert probability_of_improvement(x, y) == (0.5 + 1 + 2 + 4) / 16  # 0 ties 0; 1, 3 and 6 beat 1, 2 and 4 ys
    draws = np.array(list(itertools.product(range(4), repeat=4)))
    every = probability_of_improvement(x[draws][:, None, :], y[draws][None, :, :]).ravel()
    lo, hi = exact_percentiles(every)
    assert (lo, hi) == (0.0, 0.875)
    got = bootstrap_ci(x, probability_of_improvement, resamples=50_000, seed=0, others=(y,))
    assert got == (pytest.approx(lo), pytest.approx(hi))
    assert np.isnan(bootstrap_ci(x, probability_of_improvement, others=(y[:1],))).all()  # no interval from 1 seed


def rliable_or_skip():
    """``(rliable.library, rliable.metrics)``, or skip: rliable needs arch < 8, whose import fails
    under pandas 3 (a TypeError, not an ImportError)."""
    try:
        from rliable import library, metrics
    except (ImportError, TypeError) as error:
        pytest.skip(f"rliable is not importable here: {error}")
    return library, metrics


def test_the_statistics_agree_with_rliable():
    """The same scores through rliable: the IQM and the probability of improvement exactly, the
    intervals within bootstrap noise (rliable draws from numpy's global RandomState, scipy from its
    own generator: the same distribution, other draws). Between bootstrap seeds, the IQM bounds of
    20000 resamples vary by about 0.2% of the scores' range (standard deviation) and those of the
    probability of 5000 resamples by about 0.006; the tolerances, 1% and 0.03, are over 3 standard
    deviations of the difference of two such estimates."""
    library, metrics = rliable_or_skip()
    rng = np.random.default_rng(0)
    x, y = rng.normal(100, 30, 10).round(), rng.normal(90, 30, 7).round()
    y[:2] = x[:2]  # ties
    assert iqm(x) == metrics.aggregate_iqm(x[:, None])
    assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x[:, None], y[:, None]))
    np.random.seed(0)
    _, iqm_ci = library.get_interval_estimates(
        {"x": x[:, None]}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=20_000
    )
    spread = x.max() - x.min()  # the scores' range
    assert bootstrap_ci(x, iqm, resamples=20_000) == pytest.approx(iqm_ci["x"].ravel(), abs=0.01 * spread)
    _, poi_ci = library.get_interval_estimates(
        {"xy": [x[:, None], y[:, None]]},
        lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
        reps=5_000,
    )
    ours = bootstrap_ci(x, probability_of_improvement, resamples=5_000, others=(y,))
    assert ours == pytest.approx(poi_ci["xy"].ravel(), abs=0.03)


# --- runs ---


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two tiny counting-env runs that evaluate at steps 100, 200, 300 (3 and 2 seeds, two
    learning rates) and a sweep of 2 settings x 2 seeds, with their summaries."""
    from jaxdqn.host.training import sweep, train

    register()
    root = tmp_path_factory.mktemp("compare")
    a = train(counting_config(num_seeds=3, loop=LOOP, out=str(root / "a")), progress=False)
    slow = OptimizerConfig(learning_rate=1e-2)
    b = train(counting_config(num_seeds=2, loop=LOOP, optim=slow, out=str(root / "b")), progress=False)
    settings = [{"learning_rate": 1e-3}, {"learning_rate": 1e-2}]
    s = sweep(counting_config(num_seeds=2, loop=LOOP, out=str(root / "sw")), settings, progress=False)
    return {"root": root, "a": a, "b": b, "sw": s}


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    status = cli.main(["compare", *map(str, argv)])
    out, err = capsys.readouterr()
    return status, out, err


def eval_rows(run_dir, setting=None) -> dict[int, list[float]]:
    """Each seed's eval returns in step order, read from metrics.jsonl by hand."""
    per_seed: dict[int, list[float]] = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "eval_return" in row and row.get("setting") == setting:
            per_seed.setdefault(row["seed"], []).append(row["eval_return"])
    return per_seed


def copy_run(source, target, *, env_id=None, drop=lambda row: False):
    """A copy of the run ``source`` at ``target``, its config's env id replaced and the rows
    ``drop`` selects left out."""
    shutil.copytree(source, target)
    if env_id is not None:
        config = json.loads((target / "config.json").read_text())
        (target / "config.json").write_text(json.dumps({**config, "env_id": env_id}))
    rows = [json.loads(line) for line in (target / "metrics.jsonl").read_text().splitlines()]
    (target / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows if not drop(row)))
    return target


def test_the_table_of_two_runs(runs, capsys):
    root = runs["root"]
    status, out, _ = run_cli(capsys, root / "a", root / "b")
    assert status == 0
    lines = out.splitlines()
    assert lines[0] == "jaxdqn-test/Counting-v0: final eval return per seed: its evaluation at step 300"
    assert "95% stratified bootstrap CIs over seeds (2000 resamples, seed 0)" in lines[1]
    assert "beats the first, a (Y), ties 1/2" in lines[2]
    assert lines[4].split() == ["entry", "seeds", "mean", "IQM", "IQM", "95%", "CI", "P(X", ">", "Y)", "P", "95%", "CI"]
    a, b = (np.array(runs[k].summary["final_eval_return"]) for k in "ab")
    row_a, row_b = lines[5].split(), lines[6].split()
    assert row_a[:4] == ["a", "3", f"{a.mean():.2f}", f"{iqm(a):.2f}"] and row_a[-2:] == ["-", "-"]
    assert row_b[:4] == ["b", "2", f"{b.mean():.2f}", f"{iqm(b):.2f}"]
    assert row_b[-3] == f"{probability_of_improvement(b, a):.2f}"
    assert run_cli(capsys, root / "a", root / "b")[1] == out  # --seed 0 by default: the same output


def test_json_holds_every_entry_with_its_scores_and_intervals(runs, capsys):
    root = runs["root"]
    status, out, _ = run_cli(capsys, root / "a", root / "b", "--json", "--reps", "500", "--seed", "3")
    assert status == 0
    result = json.loads(out)
    assert {k: result[k] for k in ("env_id", "metric", "eval_steps", "level", "reps", "seed")} == {
        "env_id": "jaxdqn-test/Counting-v0",
        "metric": "final",
        "eval_steps": [100, 200, 300],
        "level": 0.95,
        "reps": 500,
        "seed": 3,
    }
    first, second = result["entries"]
    assert set(first) == {
        *("label", "run_dir", "setting", "params", "num_seeds", "scores", "mean", "iqm", "iqm_ci95"),
        *("p_improvement", "p_improvement_ci95"),
    }
    assert (first["label"], first["run_dir"], first["setting"], first["params"]) == ("a", str(root / "a"), None, None)
    # the last eval row of each seed is summary.json's final eval return
    assert first["scores"] == runs["a"].summary["final_eval_return"]
    assert second["scores"] == runs["b"].summary["final_eval_return"]
    assert first["p_improvement"] is None and first["p_improvement_ci95"] is None
    lo, hi = bootstrap_ci(np.array(first["scores"]), iqm, resamples=500, seed=3)
    assert first["iqm_ci95"] == [lo, hi] and lo <= first["iqm"] <= hi
    assert second["p_improvement"] == probability_of_improvement(second["scores"], first["scores"])
    lo, hi = second["p_improvement_ci95"]
    assert 0 <= lo <= second["p_improvement"] <= hi <= 1


def test_auc_is_each_seeds_area_under_its_eval_curve(runs, capsys):
    root = runs["root"]
    result = json.loads(run_cli(capsys, root / "a", "--metric", "auc", "--json")[1])
    assert result["metric"] == "auc" and len(result["entries"]) == 1  # one entry is a table too
    # evaluations at 100, 200 and 300: (v1 / 2 + v2 + v3 / 2) / 2
    by_hand = [(v[0] / 2 + v[1] + v[2] / 2) / 2 for v in eval_rows(root / "a").values()]
    assert result["entries"][0]["scores"] == pytest.approx(by_hand)
    text = run_cli(capsys, root / "a", "--metric", "auc")[1]
    assert "area under the eval curve per seed, per env step: trapezoids over steps 100, 200, 300 (3" in text


def test_an_entry_of_one_seed_has_no_intervals(runs, tmp_path):
    one = copy_run(runs["root"] / "b", tmp_path / "one", drop=lambda row: row.get("seed") == 1)
    second = compare_lib.compare([runs["root"] / "a", one])["entries"][1]
    assert second["num_seeds"] == 1 and second["iqm"] == second["scores"][0]
    assert second["iqm_ci95"] is None and second["p_improvement_ci95"] is None
    assert second["p_improvement"] == probability_of_improvement(
        second["scores"], runs["a"].summary["final_eval_return"]
    )
    assert "     -" in compare_lib.report(compare_lib.compare([one]))


def test_each_setting_of_a_sweep_is_an_entry(runs, capsys):
    root = runs["root"]
    result = compare_lib.compare([root / "sw", root / "a"])
    labels = [entry["label"] for entry in result["entries"]]
    assert labels == ["sw: lr=0.001", "sw: lr=0.01", "a"]
    final = runs["sw"].summary["final_eval_return"]  # setting-major: member m is setting m // 2, seed m % 2
    assert [entry["scores"] for entry in result["entries"][:2]] == [final[:2], final[2:]]
    assert [entry["setting"] for entry in result["entries"]] == [0, 1, None]
    assert result["entries"][1]["params"] == {"learning_rate": 0.01}
    assert result["entries"][1]["scores"] == [v[-1] for v in eval_rows(root / "sw", setting=1).values()]
    assert "sw: lr=0.01" in run_cli(capsys, root / "sw")[1]


def test_entries_of_another_env_or_schedule_are_refused_by_name(runs, tmp_path, capsys):
    a, b = runs["root"] / "a", runs["root"] / "b"
    other_env = copy_run(b, tmp_path / "acro", env_id="Acrobot-v1")
    status, _, err = run_cli(capsys, a, other_env)
    assert status == 2
    assert f"{a} evaluates jaxdqn-test/Counting-v0, {other_env} Acrobot-v1: compare runs of one env" in err
    later = copy_run(b, tmp_path / "later", drop=lambda row: "eval_return" in row and row["step"] == 100)
    with pytest.raises(ValueError) as refused:
        compare_lib.compare([a, later])
    assert str(refused.value) == (
        "a evaluates at steps 100, 200, 300 (3 evaluations), later at steps 200, 300 (2 evaluations): "
        "compare runs with one evaluation schedule (the same --total-steps and --loop.eval-every)"
    )


def test_what_is_not_a_run_with_evaluations_is_refused_by_name(runs, tmp_path):
    a = runs["root"] / "a"
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"'.*empty' is not a run folder: it has no config.json \(jaxdqn train"):
        compare_lib.compare([a, tmp_path / "empty"])
    with pytest.raises(ValueError, match=r"'.*missing' is not a run folder: there is no such directory"):
        compare_lib.compare([tmp_path / "missing"])
    no_evals = copy_run(a, tmp_path / "no-evals", drop=lambda row: "eval_return" in row)
    with pytest.raises(ValueError, match=r".*no-evals: metrics.jsonl has no 'eval_return' rows"):
        compare_lib.compare([a, no_evals])
    gap = copy_run(
        a, tmp_path / "gap", drop=lambda row: "eval_return" in row and row["seed"] == 1 and row["step"] == 200
    )
    with pytest.raises(ValueError, match=r"^gap: seed 1 has no eval_return at step 200"):
        compare_lib.compare([gap])


def test_bad_arguments_are_refused_before_any_run_is_read(tmp_path, capsys):
    missing = tmp_path / "missing"  # never read: each argument is refused first
    with pytest.raises(ValueError, match=r"metric='median' is unknown: choose one of final, auc"):
        compare_lib.compare([missing], metric="median")
    with pytest.raises(ValueError, match=r"reps=0 is invalid: the bootstrap needs a whole number of resamples >= 1"):
        compare_lib.compare([missing], reps=0)
    with pytest.raises(ValueError, match=r"seed=1.5 is invalid"):
        compare_lib.compare([missing], seed=1.5)
    with pytest.raises(ValueError, match=r"plot='.*c.svg' must be a .png file"):
        compare_lib.compare([missing], plot=tmp_path / "c.svg")
    with pytest.raises(ValueError, match=r"run_dirs=\[\] must be a non-empty list of run folders"):
        compare_lib.compare([])
    status, _, err = run_cli(capsys, missing, "--metric", "median")
    assert status == 2 and "argument --metric: invalid choice: 'median'" in err


def test_the_plot_draws_curves_and_intervals(runs, tmp_path, capsys):
    root = runs["root"]
    status, out, _ = run_cli(capsys, root / "a", root / "sw", "--plot", tmp_path / "c.png")
    assert status == 0 and out.splitlines()[-1] == f"wrote {tmp_path / 'c.png'}"
    with Image.open(tmp_path / "c.png") as image:
        assert image.size == (1100, 400)
    result = json.loads(run_cli(capsys, root / "a", "--json", "--plot", tmp_path / "d.png")[1])
    assert result["plot"] == str(tmp_path / "d.png") and (tmp_path / "d.png").is_file()


BASE_ONLY = """
import importlib.abc, sys
class Extras(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("matplotlib", "pandas"):
            raise ModuleNotFoundError(f"{name} comes with an extra")
sys.meta_path.insert(0, Extras())
from jaxdqn import cli
sys.exit(cli.main(sys.argv[1:]))
"""


def test_compare_needs_no_extra_but_the_plot_names_its_own(runs, tmp_path):
    a = str(runs["root"] / "a")
    done = subprocess.run([sys.executable, "-c", BASE_ONLY, "compare", a], capture_output=True, text=True)
    assert done.returncode == 0 and "jaxdqn-test/Counting-v0" in done.stdout, done.stderr[-2000:]
    argv = [sys.executable, "-c", BASE_ONLY, "compare", a, "--plot", str(tmp_path / "c.png")]
    done = subprocess.run(argv, capture_output=True, text=True)
    assert done.returncode == 2 and "needs matplotlib; pip install -e '.[plot]'" in done.stderr


# --- load_run ---


def test_load_run_gives_the_config_summary_and_rows(runs):
    root, trained = runs["root"], runs["a"]
    run = jaxdqn.load_run(root / "a")
    assert jaxdqn.load_run is load_run and isinstance(run, jaxdqn.Run)
    assert isinstance(run.config, TrainConfig) and run.config == trained.config
    assert run.summary == json.loads((root / "a" / "summary.json").read_text())
    assert run.summary["final_eval_return"] == trained.summary["final_eval_return"]
    assert run.rows == [json.loads(line) for line in (root / "a" / "metrics.jsonl").read_text().splitlines()]
    assert run.settings is None and run.path == root / "a"
    steps, values = run.curves("eval_return")
    assert steps.tolist() == [100, 200, 300] and values[:, -1].tolist() == trained.summary["final_eval_return"]
    swept = load_run(root / "sw")
    assert swept.settings == [{"learning_rate": 0.001}, {"learning_rate": 0.01}]
    assert {row["setting"] for row in swept.rows if "eval_return" in row} == {0, 1}


def test_load_run_frames_the_rows_with_pandas(runs, monkeypatch):
    pandas = pytest.importorskip("pandas")
    run = load_run(runs["root"] / "a")
    frame = run.frame()
    assert isinstance(frame, pandas.DataFrame) and len(frame) == len(run.rows)
    assert {"step", "seed", "eval_return", "episodic_return"} <= set(frame.columns)
    evals = frame.dropna(subset=["eval_return"])
    assert evals.groupby("seed")["eval_return"].last().tolist() == runs["a"].summary["final_eval_return"]
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(ValueError, match=r"Run.frame\(\) needs pandas; pip install -e '\.\[pandas\]'"):
        run.frame()


def test_load_run_reads_a_tabular_run_and_refuses_what_is_not_a_run(tmp_path):
    (tmp_path / "tab").mkdir()
    config = TabularConfig(total_steps=100)
    (tmp_path / "tab" / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    (tmp_path / "tab" / "metrics.jsonl").write_text(json.dumps({"step": 100, "seed": 0, "eval_return": 1.0}) + "\n")
    run = load_run(tmp_path / "tab")
    assert run.config == config and run.summary == {} and run.rows == [{"step": 100, "seed": 0, "eval_return": 1.0}]
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(ValueError, match=r"'.*half' is not a run folder: it has no metrics.jsonl"):
        load_run(tmp_path / "half")


def test_runs_of_later_seeds_pool_with_a_run_into_one_entry(runs, capsys):
    """``A+B``: runs of one config holding distinct seeds (``--first-seed``) are one entry, their
    seeds in seed order; runs of other configs, or holding a seed twice, are refused by name."""
    from jaxdqn.host.training import train

    root = runs["root"]
    late = train(counting_config(num_seeds=2, first_seed=3, loop=LOOP, out=str(root / "late")), progress=False)
    for pooled in (f"{root / 'a'}+{root / 'late'}", f"{root / 'late'}+{root / 'a'}"):
        status, out, _ = run_cli(capsys, pooled, "--json")
        assert status == 0
        (entry,) = json.loads(out)["entries"]
        assert entry["num_seeds"] == 5 and entry["label"] in ("a+late", "late+a")
        want = runs["a"].summary["final_eval_return"] + late.summary["final_eval_return"]
        np.testing.assert_allclose(entry["scores"], want)
        assert entry["run_dir"] == f"{root / 'a'}+{root / 'late'}"
    status, _, err = run_cli(capsys, f"{root / 'a'}+{root / 'b'}")
    assert status == 2 and "differ in optim.learning_rate: pool only runs of one config" in err
    status, _, err = run_cli(capsys, f"{root / 'a'}+{root / 'a'}")
    assert status == 2 and "holds seed 0 again: pool runs of distinct seeds" in err
