"""What ``jaxdqn train`` writes, and the ``eval`` and ``plot`` commands on it, end to end through
``jaxdqn.cli.main`` on two tiny CartPole runs trained once for the whole module."""

import io
import json
import re
import struct
from collections import defaultdict
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image
from tensorboardX.proto import event_pb2
from tensorboardX.record_writer import masked_crc32c

from jaxdqn import cli
from jaxdqn.host.metrics import ProgressBar, iqm

TRAIN_FLAGS = [
    "train",
    "--env-id",
    "CartPole-v1",
    "--replay.batch-size",
    "32",
    "--loop.learning-starts",
    "200",
    "--loop.eval-episodes",
    "2",
]


def read_rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``main``: 2 seeds x 1500 steps, evaluated and checkpointed every 500 steps (3 checkpoints
    kept), with TensorBoard; ``solo``: 1 seed x 600 steps, checkpointed at its end only."""
    root = tmp_path_factory.mktemp("runs")
    main, solo = root / "main", root / "solo"
    main_flags = ["--num-seeds", "2", "--total-steps", "1500", "--seed", "3", "--loop.log-every", "500"]
    main_flags += ["--loop.eval-every", "500", "--checkpoint-every", "500", "--checkpoint-keep", "3"]
    assert cli.main([*TRAIN_FLAGS, *main_flags, "--tensorboard", "--out", str(main)]) == 0
    solo_flags = ["--num-seeds", "1", "--total-steps", "600", "--seed", "4", "--loop.log-every", "300"]
    solo_flags += ["--loop.eval-every", "300", "--checkpoint-every", "0"]
    assert cli.main([*TRAIN_FLAGS, *solo_flags, "--out", str(solo)]) == 0
    return SimpleNamespace(main=main, solo=solo, rows=read_rows(main))


def run_cli(capsys, *argv):
    """``(exit code, stdout, stderr)`` of ``jaxdqn ARGV``."""
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def eval_json(capsys, tmp_path, run_dir, *flags, name="eval.json"):
    """``jaxdqn eval RUN_DIR FLAGS --json FILE``: ``(the JSON result, stdout)``."""
    path = tmp_path / name
    code, out, err = run_cli(capsys, "eval", run_dir, *flags, "--json", path)
    assert code == 0, err
    return json.loads(path.read_text()), out


def flat(text):
    """``text`` with tyro's box borders dropped and whitespace runs made single spaces."""
    return " ".join(text.replace("│", " ").split())


# ---------------------------------------------------------------- the output folder


def test_train_writes_checkpoints_at_every_period(runs):
    steps = sorted(int(p.name) for p in (runs.main / "checkpoints").iterdir() if p.is_dir())
    assert steps == [500, 1000, 1500]
    assert [p.name for p in (runs.solo / "checkpoints").iterdir() if p.is_dir()] == ["600"]
    config = json.loads((runs.main / "config.json").read_text())
    assert config["tensorboard"] is True and config["checkpoint_every"] == 500 and config["num_seeds"] == 2
    evals = [(r["step"], r["seed"]) for r in runs.rows if "eval_return" in r]
    assert evals == [(step, seed) for step in (500, 1000, 1500) for seed in (0, 1)]


def test_summary_stats_have_iqm_and_a_ci_around_the_mean(runs):
    summary = json.loads((runs.main / "summary.json").read_text())
    final = summary["final_eval_return"]
    assert final == [r["eval_return"] for r in runs.rows if "eval_return" in r and r["step"] == 1500]
    stats = summary["final_eval_return_stats"]
    assert stats["mean"] == pytest.approx(np.mean(final)) and stats["std"] == pytest.approx(np.std(final))
    assert stats["iqm"] == pytest.approx(iqm(final))
    lo, hi = stats["ci95"]
    assert lo <= stats["mean"] <= hi
    assert min(final) <= lo and hi <= max(final)  # a bootstrap mean never leaves the data's range
    solo = json.loads((runs.solo / "summary.json").read_text())["final_eval_return_stats"]
    assert solo["ci95"] is None and solo["std"] == 0.0 and solo["iqm"] == solo["mean"]


# ---------------------------------------------------------------- the progress bar


def test_progress_bar_sps_counts_member_steps_since_its_start_on_a_file():
    """SPS as summary.json's: env steps of all members since the bar started (a resumed run's
    first step, here 1,000), per second of the bar's clock; on a stream that is no terminal,
    where tqdm's own rate stays unset."""
    stream, now = io.StringIO(), [100.0]
    bar = ProgressBar(10_000, 4, initial=1_000, stream=stream, clock=lambda: now[0])
    now[0] = 102.0
    bar.update(3_000, [])  # 2,000 steps x 4 members in 2 s
    assert bar.bar.postfix == "SPS=4,000"
    now[0] = 104.0
    bar.update(5_000, [{"episodic_return": 20.0}])
    bar.close()
    assert bar.bar.postfix.startswith("SPS=4,000") and "SPS=4,000, return=20.0" in stream.getvalue()
    assert "SPS=0" not in stream.getvalue()


# ---------------------------------------------------------------- tensorboard


def read_events(run_dir):
    """Every ``Event`` of ``run_dir/tensorboard``, parsing the TFRecord framing (uint64 length,
    masked crc32c of it, the data, masked crc32c of the data) and checking both CRCs."""
    files = sorted((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    assert files, "no event file"
    events = []
    for file in files:
        data, offset = file.read_bytes(), 0
        while offset < len(data):
            header = data[offset : offset + 8]
            (length,) = struct.unpack("<Q", header)
            (length_crc,) = struct.unpack("<I", data[offset + 8 : offset + 12])
            assert length_crc == masked_crc32c(header)
            payload = data[offset + 12 : offset + 12 + length]
            (payload_crc,) = struct.unpack("<I", data[offset + 12 + length : offset + 16 + length])
            assert len(payload) == length and payload_crc == masked_crc32c(payload)
            event = event_pb2.Event()
            event.ParseFromString(payload)
            events.append(event)
            offset += 16 + length
        assert offset == len(data), "a truncated record at the end of the file"
    return events


def scalars_of(events):
    """``{tag: [(step, value), ...]}`` in file order."""
    scalars = defaultdict(list)
    for event in events:
        for value in event.summary.value:
            scalars[value.tag].append((event.step, value.simple_value))
    return dict(scalars)


def test_tensorboard_scalars_equal_the_metric_rows(runs):
    events = read_events(runs.main)
    assert events[0].file_version.startswith("brain.Event")
    scalars = scalars_of(events)
    assert {"eval_return/seed_0", "eval_return/seed_1", "episodic_return/seed_0", "loss/seed_0"} <= set(scalars)
    for seed in (0, 1):
        rows = [r for r in runs.rows if "eval_return" in r and r["seed"] == seed]
        evals = [(r["step"], np.float32(r["eval_return"])) for r in rows]
        assert [s for s, _ in evals] == [500, 1000, 1500]
        assert scalars[f"eval_return/seed_{seed}"] == evals
    # every numeric field of every row, and nothing else, at the row's env step
    expected = defaultdict(list)
    for row in runs.rows:
        for name, value in row.items():
            if name not in ("step", "seed") and isinstance(value, (int, float)):
                expected[f"{name}/seed_{row['seed']}"].append((row["step"], np.float32(value)))
    assert scalars == dict(expected)


def test_tensorboard_without_out_is_rejected(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(capsys, "train", "--env-id", "CartPole-v1", "--tensorboard")
    assert code == 2
    assert "tensorboard=True is invalid: it needs out=" in flat(err)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- eval


def test_eval_prints_per_seed_and_over_seed_stats_that_match_its_json(runs, capsys, tmp_path):
    result, out = eval_json(capsys, tmp_path, runs.main, "--episodes", "3", "--seed", "11")
    assert (result["env_id"], result["step"], result["episodes"], result["epsilon"], result["seed"]) == (
        "CartPole-v1",
        1500,
        3,
        0.0,
        11,
    )
    assert result["run_dir"] == str(runs.main) and "video" not in result
    returns = np.array(result["returns"])
    assert returns.shape == (2, 3) and np.all(returns >= 1) and np.all(returns == np.round(returns))
    per_seed = result["per_seed"]
    assert [row["mean"] for row in per_seed] == pytest.approx(returns.mean(axis=1).tolist())
    assert [row["std"] for row in per_seed] == pytest.approx(returns.std(axis=1).tolist())
    over = result["over_seeds"]
    means = [row["mean"] for row in per_seed]
    assert over["mean"] == pytest.approx(np.mean(means)) and over["std"] == pytest.approx(np.std(means))
    assert over["iqm"] == pytest.approx(iqm(means))
    assert over["ci95"][0] <= over["mean"] <= over["ci95"][1]

    lines = out.splitlines()
    assert lines[0] == "CartPole-v1 at step 1500, 3 episodes per seed, epsilon 0.0:"
    printed = [re.fullmatch(r"  seed (\d+): (-?\d+\.\d\d) \+- (\d+\.\d\d)", line) for line in lines[1:3]]
    assert all(printed), lines
    assert [(int(m[1]), m[2], m[3]) for m in printed] == [
        (s, f"{row['mean']:.2f}", f"{row['std']:.2f}") for s, row in enumerate(per_seed)
    ]
    ci = over["ci95"]
    assert lines[3] == (
        f"over 2 seeds: {over['mean']:.2f} +- {over['std']:.2f} (IQM {over['iqm']:.2f}, "
        f"95% CI [{ci[0]:.2f}, {ci[1]:.2f}])"
    )


def test_eval_of_a_single_seed_run_has_no_ci(runs, capsys, tmp_path):
    result, out = eval_json(capsys, tmp_path, runs.solo, "--episodes", "2")
    assert result["step"] == 600 and np.array(result["returns"]).shape == (1, 2)
    assert result["over_seeds"]["ci95"] is None
    assert out.splitlines()[-1].startswith("over 1 seeds: ") and "CI" not in out


def test_eval_of_the_final_checkpoint_reproduces_the_training_evaluation(runs, capsys, tmp_path):
    # the training loop evaluates its k-th time with seed = cfg.seed + 7919 * k (jaxdqn/loop.py)
    config = json.loads((runs.main / "config.json").read_text())
    num_evals = sum(1 for r in runs.rows if "eval_return" in r and r["seed"] == 0)
    seed = config["seed"] + 7919 * num_evals
    result, _ = eval_json(capsys, tmp_path, runs.main, "--episodes", config["loop"]["eval_episodes"], "--seed", seed)
    summary = json.loads((runs.main / "summary.json").read_text())
    assert [row["mean"] for row in result["per_seed"]] == summary["final_eval_return"]


def test_eval_is_deterministic_for_a_seed_and_epsilon_1_is_a_random_policy(runs, capsys, tmp_path):
    flags = ["--episodes", "10", "--seed", "5"]
    greedy, _ = eval_json(capsys, tmp_path, runs.main, *flags, name="greedy.json")
    again, _ = eval_json(capsys, tmp_path, runs.main, *flags, name="again.json")
    assert again["returns"] == greedy["returns"]
    noisy = [eval_json(capsys, tmp_path, runs.main, *flags, "--epsilon", "0.3", name=f"e{i}.json")[0] for i in (1, 2)]
    assert noisy[0]["returns"] == noisy[1]["returns"] and noisy[0]["epsilon"] == 0.3
    random, out = eval_json(capsys, tmp_path, runs.main, *flags, "--epsilon", "1.0", name="random.json")
    assert "epsilon 1.0:" in out.splitlines()[0]
    assert random["returns"] != greedy["returns"]
    assert 12 <= random["over_seeds"]["mean"] <= 40  # a uniform policy on CartPole lasts about 22 steps
    other, _ = eval_json(capsys, tmp_path, runs.main, "--episodes", "10", "--seed", "6", "--epsilon", "1.0")
    assert other["returns"] != random["returns"]


def test_eval_of_an_older_checkpoint(runs, capsys, tmp_path):
    result, out = eval_json(capsys, tmp_path, runs.main, "--checkpoint", "500", "--episodes", "2")
    assert result["step"] == 500 and out.startswith("CartPole-v1 at step 500,")
    latest, _ = eval_json(capsys, tmp_path, runs.main, "--episodes", "2", name="latest.json")
    assert latest["step"] == 1500


def test_eval_of_an_unsaved_checkpoint_lists_the_saved_steps(runs, capsys, tmp_path):
    code, out, err = run_cli(capsys, "eval", runs.main, "--checkpoint", "700", "--json", tmp_path / "x.json")
    assert code == 2 and out == ""
    assert err == "jaxdqn eval: error: checkpoint=700 is not saved; saved steps: [500, 1000, 1500]\n"
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--episodes", "0"], "episodes=0 is invalid: must be an integer >= 1"),
        (["--episodes", "-3"], "episodes=-3 is invalid"),
        (["--epsilon", "1.5"], "epsilon=1.5 is invalid: must be a finite number in [0.0, 1.0]"),
        (["--epsilon", "-0.1"], "epsilon=-0.1 is invalid"),
        (["--epsilon", "nan"], "epsilon=nan is invalid"),
        (["--seed", "-1"], "seed=-1 is invalid"),
        (["--video", "x.avi"], "video='x.avi' is invalid: it must be a file path ending in .mp4"),
    ],
)
def test_eval_bad_arguments_are_named(runs, capsys, tmp_path, monkeypatch, flags, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, "eval", runs.main, *flags)
    assert code == 2 and out == ""
    assert err.startswith("jaxdqn eval: error: ") and message in err
    assert list(tmp_path.iterdir()) == []  # no video or other file


def test_eval_needs_a_run_folder_with_checkpoints(runs, capsys, tmp_path):
    plain = tmp_path / "not-a-run"
    plain.mkdir()
    code, _, err = run_cli(capsys, "eval", plain)
    assert code == 2 and err.startswith("jaxdqn eval: error: ")
    assert f"run_dir='{plain}' has no checkpoints/ folder" in err
    code, _, err = run_cli(capsys, "eval", tmp_path / "missing")
    assert code == 2 and f"'{tmp_path / 'missing'}'" in err
    (plain / "checkpoints").mkdir()
    code, _, err = run_cli(capsys, "eval", plain)
    assert code == 2 and "no complete checkpoint in" in err and str(plain) in err


def test_eval_records_an_mp4_video(runs, capsys, tmp_path):
    video = tmp_path / "videos" / "new" / "out.mp4"
    result, out = eval_json(capsys, tmp_path, runs.main, "--episodes", "2", "--video", video)
    assert result["video"] == str(video)
    assert f"video of seed 0: {video}" in out.splitlines()
    data = video.read_bytes()
    assert len(data) > 1000 and data[4:8] == b"ftyp"
    assert [p.name for p in video.parent.iterdir()] == ["out.mp4"]


# ---------------------------------------------------------------- plot


def png_size(path):
    with Image.open(path) as image:
        assert image.format == "PNG"
        return image.size


def test_plot_one_run(runs, capsys, tmp_path):
    out = tmp_path / "one.png"
    code, stdout, err = run_cli(capsys, "plot", runs.main, "--out", out)
    assert code == 0, err
    assert stdout == f"wrote {out}\n" and png_size(out) == (1100, 400)


def test_plot_two_runs_with_labels_and_iqm(runs, capsys, tmp_path):
    mean_png, iqm_png = tmp_path / "mean.png", tmp_path / "figs" / "iqm.png"
    code, _, err = run_cli(capsys, "plot", runs.main, runs.solo, "--out", mean_png, "--labels", "two", "one")
    assert code == 0, err
    code, _, err = run_cli(capsys, "plot", runs.main, runs.solo, "--out", iqm_png, "--iqm")
    assert code == 0, err
    assert png_size(mean_png) == png_size(iqm_png) == (1100, 400)
    assert mean_png.read_bytes() != iqm_png.read_bytes()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--out", "curves.jpg"], "out='curves.jpg' must be a .png file"),
        (["--out", "curves"], "out='curves' must be a .png file"),
        (["--out", "c.png", "--labels", "a", "b"], "labels=['a', 'b'] has 2 labels for 1 run_dirs"),
    ],
)
def test_plot_bad_arguments_are_named(runs, capsys, tmp_path, monkeypatch, extra, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, "plot", runs.main, *extra)
    assert code == 2 and out == ""
    assert err == f"jaxdqn plot: error: {message}\n"
    assert list(tmp_path.iterdir()) == []
