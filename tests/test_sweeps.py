"""Sweeps: members equal plain runs, settings parsing and refusals, outputs, resume."""

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import envs_for_tests
import numpy as np
import pytest
from envs_for_tests import counting_config
from flat import flat

from jaxdqn import cli
from jaxdqn.config import LoopConfig, with_hyper
from jaxdqn.host.plots import make_figure
from jaxdqn.host.sweeps import grid, random_settings, resolve, setting_label
from jaxdqn.host.training import resume, sweep, train
from jaxdqn.presets import get_preset

envs_for_tests.register()

SETTINGS = [{"learning_rate": 1e-3, "gamma": 0.98}, {"learning_rate": 3e-4, "gamma": 0.99}]


def member_rows(rows, setting):
    return [{k: v for k, v in r.items() if k != "setting"} for r in rows if r["setting"] == setting]


def assert_rows_match(rows, expected):
    """The same rows, float metrics to float32 rounding: a sum over one member's gradient may
    round otherwise in a program over another number of members."""
    assert [sorted(r) for r in rows] == [sorted(r) for r in expected]
    for row, want in zip(rows, expected, strict=True):
        for key, value in row.items():
            if isinstance(value, float):
                np.testing.assert_allclose(value, want[key], rtol=1e-6, err_msg=key)
            else:
                assert value == want[key], key


def test_a_sweep_member_equals_the_plain_run_of_its_setting(tmp_path):
    base = dataclasses.replace(
        get_preset("cartpole-per"),
        num_seeds=2,
        total_steps=2000,
        loop=LoopConfig(
            learning_starts=500, train_freq=4, log_every=500, eval_every=1000, eval_episodes=2, eval_epsilon=0.3
        ),
    )
    swept = sweep(dataclasses.replace(base, out=str(tmp_path / "sweep")), SETTINGS, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "sweep" / "metrics.jsonl").read_text().splitlines()]
    assert {r["setting"] for r in rows} == {0, 1}
    for k in (0, 1):
        plain = train(
            dataclasses.replace(with_hyper(base, SETTINGS[k]), out=str(tmp_path / f"plain{k}")), progress=False
        )
        np.testing.assert_allclose(
            flat(swept.state.agent.params)[2 * k : 2 * k + 2], flat(plain.state.agent.params), rtol=1e-6
        )
        plain_rows = [json.loads(line) for line in (tmp_path / f"plain{k}" / "metrics.jsonl").read_text().splitlines()]
        assert_rows_match(member_rows(rows, k), plain_rows)
        assert swept.summary["final_eval_return"][2 * k : 2 * k + 2] == plain.summary["final_eval_return"]
    # the two settings really differ
    assert not np.allclose(flat(swept.state.agent.params)[:2], flat(swept.state.agent.params)[2:])


def test_grid_is_the_product_in_order_with_aliases_and_types():
    assert grid(["lr=1e-4,1e-3", "agent.target_update_period=10,20"]) == [
        {"learning_rate": 1e-4, "target_update_period": 10},
        {"learning_rate": 1e-4, "target_update_period": 20},
        {"learning_rate": 1e-3, "target_update_period": 10},
        {"learning_rate": 1e-3, "target_update_period": 20},
    ]
    assert resolve("exploration-fraction") == "exploration_fraction" and resolve("replay.gamma") == "gamma"
    assert setting_label({"learning_rate": 1e-4, "gamma": 0.99}) == "lr=0.0001 gamma=0.99"


@pytest.mark.parametrize(
    ("specs", "message"),
    [
        (["batch_size=32,64"], "batch_size cannot vary within one sweep: it changes array shapes or the compiled"),
        (["network.hidden_sizes=64"], "network.hidden_sizes cannot vary within one sweep"),
        (["replay.n_step=1,3"], "replay.n_step cannot vary within one sweep"),
        (["network.v_max=50,100"], "network.v_max cannot vary within one sweep"),
        (["num_atoms=21,51"], "num_atoms cannot vary within one sweep"),
        (["momentum=0.9"], "'momentum' is not a sweepable hyperparameter; choose from lr, learning_rate"),
        (["lr"], "must look like NAME=VALUES"),
        (["lr=fast"], "learning_rate='fast' is not a number"),
        (["target_update_period=2.5"], "target_update_period='2.5' must be a whole number"),
        (["lr=1e-3", "lr=1e-4"], "--grid names learning_rate twice"),
        (["gamma="], "lists no values"),
    ],
)
def test_grid_refusals_say_why(specs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("[", r"\[")):
        grid(specs)


def test_random_settings_are_seeded_draws_inside_their_ranges():
    specs = ["lr=1e-5:1e-2:log", "gamma=0.9:0.999", "target_update_period=10:100"]
    drawn = random_settings(specs, 200, seed=3)
    assert drawn == random_settings(specs, 200, seed=3) != random_settings(specs, 200, seed=4)
    lr = np.array([d["learning_rate"] for d in drawn])
    assert lr.min() >= 1e-5 and lr.max() <= 1e-2
    assert 0.3 < np.mean(np.log10(lr) < -3.5) < 0.7  # log-uniform: half the draws below the log midpoint
    assert all(0.9 <= d["gamma"] <= 0.999 and isinstance(d["target_update_period"], int) for d in drawn)
    with pytest.raises(ValueError, match="needs LO < HI"):
        random_settings(["gamma=0.99:0.9"], 2, seed=0)
    with pytest.raises(ValueError, match="must be NAME=LO:HI or NAME=LO:HI:log"):
        random_settings(["gamma=0.9,0.99"], 2, seed=0)
    with pytest.raises(ValueError, match="--random 0 is invalid"):
        random_settings(["gamma=0.9:0.99"], 0, seed=0)


def test_a_bad_setting_value_is_refused_before_any_compute():
    with pytest.raises(ValueError, match=r"learning_rate=-0\.1 is invalid"):
        sweep(counting_config(), [{"learning_rate": 1e-3}, {"learning_rate": -0.1}], progress=False)
    with pytest.raises(ValueError, match="every setting must name the same hyperparameters"):
        sweep(counting_config(), [{"learning_rate": 1e-3}, {"gamma": 0.9}], progress=False)
    with pytest.raises(ValueError, match=r"settings=\[\] is invalid"):
        sweep(counting_config(), [], progress=False)


@pytest.mark.slow
def test_sweep_cli_writes_members_table_and_per_setting_plot_lines(tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["sweep", "--env-id", "jaxdqn-test/Counting-v0", "--num-seeds", "2", "--num-envs", "2"]
    args += ["--total-steps", "300", "--replay.capacity", "1000", "--replay.batch-size", "16"]
    args += ["--loop.learning-starts", "32", "--loop.train-freq", "4", "--loop.log-every", "100"]
    args += ["--loop.eval-every", "150", "--loop.eval-episodes", "2", "--checkpoint-every", "150", "--out", str(out)]
    assert cli.main([*args, "--grid", "lr=1e-3,1e-2", "tau=0.5,1.0"]) == 0
    printed = capsys.readouterr().out
    assert "lr=0.001 tau=0.5:" in printed and "lr=0.01 tau=1:" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert [(m["setting"], m["seed"]) for m in summary["members"]] == [(k, i) for k in range(4) for i in range(2)]
    assert summary["members"][3]["params"] == {"learning_rate": 1e-3, "tau": 1.0}
    assert summary["members"][3]["final_eval_return"] == summary["final_eval_return"][3]
    table = list(csv.DictReader((out / "sweep.csv").read_text().splitlines()))
    assert [r["setting"] for r in table] == ["0", "1", "2", "3"] and set(table[0]) >= {"learning_rate", "tau", "iqm"}
    finals = np.array(summary["final_eval_return"]).reshape(4, 2)
    np.testing.assert_allclose([float(r["mean"]) for r in table], finals.mean(axis=1))
    legend = [t.get_text() for t in make_figure([out]).axes[0].get_legend().get_texts()]
    assert legend == [f"sweep: {setting_label(s)}" for s in json.loads((out / "sweep.json").read_text())["settings"]]
    assert cli.main(["eval", str(out), "--episodes", "2", "--json", str(tmp_path / "eval.json")]) == 0
    evaluated = json.loads((tmp_path / "eval.json").read_text())
    assert len(evaluated["returns"]) == 8 and [s["params"] for s in evaluated["settings"]] == [
        s["params"] for s in summary["settings"]
    ]
    # a sweep resumes like a run: extend it by 100 steps
    extended = resume(out, total_steps=400, progress=False)
    assert extended.settings == json.loads((out / "sweep.json").read_text())["settings"]
    assert len(extended.summary["members"]) == 8
    assert json.loads((out / "summary.json").read_text())["total_steps"] == 400


def test_sweep_cli_refuses_a_shape_changing_setting(capsys):
    assert cli.main(["sweep", "--grid", "replay.capacity=1000,2000"]) == 2
    assert "replay.capacity cannot vary within one sweep" in capsys.readouterr().err


SHARDED_RUN = """
import json, sys
import jax, numpy as np
sys.path.insert(0, {tests!r})
import envs_for_tests
from envs_for_tests import counting_config
from jaxdqn.host.training import sweep
envs_for_tests.register()
result = sweep(counting_config(), [{{"learning_rate": 1e-3}}, {{"learning_rate": 1e-2}}], progress=False)
params = jax.tree.leaves(result.state.agent.params)
vector = params[0]  # the packed parameters' first vector, [members, n]
print(json.dumps({{
    "devices": len(jax.devices()),
    "spec": [list(getattr(x.sharding, "spec", [])) for x in (vector, result.state.replay.obs)],
    "shards": [list(s.data.shape) for s in vector.addressable_shards],
    "params": [np.asarray(leaf).reshape(leaf.shape[0], -1).tolist() for leaf in params],
    "final": result.summary["final_eval_return"],
}}))
"""


def run_on_devices(count: int) -> dict:
    script = SHARDED_RUN.format(tests=str(Path(__file__).parent))
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={count}"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_members_are_sharded_over_devices_with_the_results_of_one_device():
    sharded, single = run_on_devices(4), run_on_devices(1)
    assert sharded["devices"] == 4 and single["devices"] == 1
    assert sharded["spec"] == [["members"], ["members"]] and single["spec"] != sharded["spec"]
    assert len(sharded["shards"]) == 4 and all(shape[0] == 1 for shape in sharded["shards"])  # one member each
    for got, expected in zip(sharded["params"], single["params"], strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)
    assert sharded["final"] == single["final"]


def test_members_that_do_not_divide_over_the_devices_are_refused(monkeypatch):
    import jax

    from jaxdqn import core

    devices = [jax.devices()[0]] * 3
    monkeypatch.setattr(core.jax, "local_devices", lambda: devices)
    with pytest.raises(ValueError, match=r"num_members=4 .* cannot be sharded evenly over 3 devices"):
        core.placements(4)


@pytest.mark.slow
def test_sweeping_the_clip_norm_clips_even_when_the_base_does_not(tmp_path):
    base = counting_config(loop=LoopConfig(learning_starts=32, train_freq=4, log_every=100, eval_episodes=1))
    assert base.optim.max_grad_norm is None
    swept = sweep(base, [{"max_grad_norm": 1e-3}], progress=False)
    plain = train(with_hyper(base, {"max_grad_norm": 1e-3}), progress=False)
    np.testing.assert_allclose(flat(swept.state.agent.params), flat(plain.state.agent.params), rtol=1e-6)
    unclipped = train(base, progress=False)
    assert not np.allclose(flat(swept.state.agent.params), flat(unclipped.state.agent.params))


@pytest.mark.slow
def test_a_sweep_mixing_no_clipping_and_a_clip_norm_clips_only_the_members_that_ask():
    base = counting_config(loop=LoopConfig(learning_starts=32, train_freq=4, log_every=100, eval_episodes=1))
    swept = sweep(base, [{"max_grad_norm": None}, {"max_grad_norm": 1e-3}], progress=False)
    params = flat(swept.state.agent.params).reshape(2, base.num_seeds, -1)
    plain = [flat(train(with_hyper(base, {"max_grad_norm": norm}), progress=False).state.agent.params)
             for norm in (None, 1e-3)]  # fmt: skip
    assert np.abs(plain[0] - plain[1]).max() > 1e-3  # clipping at 1e-3 changes the run
    for member, alone in zip(params, plain, strict=True):  # 4 members share one program: rounding only
        np.testing.assert_allclose(member, alone, rtol=1e-4, atol=1e-7)
