import dataclasses
import json
import logging
import os
import subprocess
import sys

import envs_for_tests
import jax
import numpy as np
import pytest
from compile_logs import compile_records, logs_compiles_in_every_thread
from envs_for_tests import counting_config as small

from jaxdqn import cli
from jaxdqn import core as core_lib
from jaxdqn.builder import build_core
from jaxdqn.config import ExplorationConfig, LoopConfig, ReplayConfig
from jaxdqn.host.loop import NonFiniteError
from jaxdqn.host.training import train
from jaxdqn.kernels.layout import RESET
from jaxdqn.presets import get_preset
from jaxdqn.replay import sum_tree

envs_for_tests.register()


@pytest.mark.parametrize("prioritized", [False, True], ids=["uniform", "prioritized"])
@pytest.mark.parametrize("capacity", [1000, 37], ids=["no-wrap", "wrapped"])
def test_reset_steps_are_never_stored_as_transitions(capacity, prioritized):
    cfg = small(replay=ReplayConfig(capacity=capacity, batch_size=16, prioritized=prioritized))
    replay = train(cfg, progress=False).state.replay
    assert envs_for_tests.check_counting_rows(replay, capacity) > 100
    assert int(replay.count[0]) == cfg.total_steps // cfg.num_envs  # one row per step, all written
    if int(replay.count[0]) <= capacity:  # the first row is the first step of an episode
        assert not np.any(np.asarray(replay.flags[:, 0]) & RESET) and np.all(np.asarray(replay.obs[:, 0]) == 0)


def test_cli_smoke_writes_the_output_contract(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(
        [
            "train",
            "--env-id",
            "CartPole-v1",
            "--num-seeds",
            "2",
            "--total-steps",
            "1200",
            "--seed",
            "3",
            "--out",
            str(out),
            "--replay.batch-size",
            "32",
            "--replay.n-step",
            "2",
            "--agent.double",
            "--network.dueling",
            "--loop.learning-starts",
            "200",
            "--loop.log-every",
            "400",
            "--loop.eval-every",
            "600",
            "--loop.eval-episodes",
            "2",
        ]
    )
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["env_id"] == "CartPole-v1" and config["replay"]["n_step"] == 2 and config["agent"]["double"]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows and all("step" in r and "seed" in r for r in rows)
    keys = set().union(*rows)
    assert {"episodic_return", "loss", "q_mean", "epsilon", "eval_return"} <= keys
    assert {r["seed"] for r in rows} == {0, 1}
    summary = json.loads((out / "summary.json").read_text())
    for key in ("env_id", "num_seeds", "total_steps", "wall_s", "sps", "final_eval_return", "eval_episodes"):
        assert key in summary
    assert summary["num_seeds"] == 2 and summary["total_steps"] == 1200 and len(summary["final_eval_return"]) == 2
    assert summary["sps"] > 0
    assert "final eval return over 2 seeds" in capsys.readouterr().out


def test_cli_preset_and_override():
    cfg = cli.parse_train_config(["--preset", "cartpole", "--num-seeds", "3", "--replay.gamma", "0.9"])
    assert cfg.num_seeds == 3 and cfg.replay.gamma == 0.9
    assert cfg.network.hidden_sizes == (120, 84) and cfg.loop.train_freq == 10


def test_per_presets_differ_from_their_uniform_twins_only_in_prioritized():
    for uniform, prioritized in (("cartpole-fast", "cartpole-per"), ("lunarlander", "lunarlander-per")):
        a, b = get_preset(uniform), get_preset(prioritized)
        assert not a.replay.prioritized and b.replay.prioritized
        assert dataclasses.replace(b, replay=dataclasses.replace(b.replay, prioritized=False)) == a
        assert b.agent.double and b.network.dueling and b.replay.n_step > 1
    cfg = cli.parse_train_config(
        ["--replay.prioritized", "--replay.alpha", "0.7", "--replay.beta0", "0.5", "--replay.priority-eps", "1e-5"]
    )
    assert (cfg.replay.prioritized, cfg.replay.alpha, cfg.replay.beta0, cfg.replay.priority_eps) == (
        True,
        0.7,
        0.5,
        1e-5,
    )


@pytest.mark.slow
def test_prioritized_training_run_counts_td_errors_and_learns(tmp_path):
    cfg = dataclasses.replace(
        get_preset("cartpole-per"),
        total_steps=20_000,
        out=str(tmp_path),
        loop=dataclasses.replace(get_preset("cartpole-per").loop, eval_every=10_000),
    )
    result = train(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["td_nonfinite"] for r in rows if "td_nonfinite" in r] and all(
        r["td_nonfinite"] == 0 for r in rows if "td_nonfinite" in r
    )
    replay = result.state.replay
    assert np.all(np.asarray(replay.synced) > 0) and np.all(np.asarray(replay.max_priority) > 0)
    assert all(r >= 100 for r in result.summary["final_eval_return"]), result.summary["final_eval_return"]


def test_cartpole_preset_is_cleanrl():
    cfg = get_preset("cartpole")
    assert (cfg.env_id, cfg.total_steps, cfg.network.hidden_sizes, cfg.network.activation) == (
        "CartPole-v1",
        500_000,
        (120, 84),
        "relu",
    )
    assert (cfg.optim.name, cfg.optim.learning_rate) == ("adam", 2.5e-4)
    assert (cfg.replay.capacity, cfg.replay.batch_size, cfg.replay.gamma, cfg.replay.n_step) == (10_000, 128, 0.99, 1)
    assert (cfg.loop.train_freq, cfg.loop.learning_starts) == (10, 10_000)
    assert cfg.agent.target_update_period * cfg.loop.train_freq == 500 and cfg.agent.tau == 1.0
    hyper = build_core(cfg, 2, obs_shape=(4,)).actor.hyperparameters
    assert (hyper["start_e"], hyper["end_e"], hyper["exploration_fraction"]) == (1.0, 0.05, 0.5)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: small(env_id="Pendulum-v1"), r"continuous action space Box.*actor-critic.*--env.wrappers"),
        (lambda: small(env_id="Blackjack-v1"), r"observation space Tuple\(Discrete\(32\).*Box or Discrete"),
        (
            lambda: small(env_id="jaxdqn-test/NeedsExtra-v0"),
            r"needs a package that is not installed.*fakephysics.*\[box2d\]",
        ),
        (lambda: small(env_id="CartPole-v9"), r"env_id='CartPole-v9' is not a registered.*CartPole-v1"),
        (lambda: get_preset("cartpol"), r"preset='cartpol' is unknown. Did you mean 'cartpole'"),
        (lambda: ReplayConfig(gamma=1.5), r"gamma=1.5 is invalid.*\[0.0, 1.0\]"),
        (lambda: ReplayConfig(n_step=0), r"n_step=0 is invalid.*>= 1"),
        (lambda: ReplayConfig(alpha=-0.5), r"alpha=-0.5 is invalid.*\[0.0, inf\)"),
        (lambda: ReplayConfig(beta0=1.5), r"beta0=1.5 is invalid.*\[0.0, 1.0\]"),
        (lambda: ReplayConfig(priority_eps=0.0), r"priority_eps=0.0 is invalid.*\(0.0, inf\)"),
        (
            lambda: small(replay=ReplayConfig(capacity=4, n_step=4, batch_size=2)),
            r"n_step=4 must be smaller than capacity=4",
        ),
        (
            lambda: small(replay=ReplayConfig(capacity=64, batch_size=8, mode="latest", prioritized=True)),
            r"mode='latest' is invalid: it does not read priorities, so it cannot be combined with prioritized=True",
        ),
        (lambda: small(replay=ReplayConfig(capacity=10, batch_size=64)), r"batch_size=64.*capacity \* num_envs = 20"),
        (lambda: small(loop=LoopConfig(learning_starts=8)), r"learning_starts=8.*>= batch_size=16"),
        (lambda: ExplorationConfig(start_e=-0.1), r"start_e=-0.1 is invalid"),
        (lambda: ExplorationConfig(end_e=1.5), r"end_e=1.5 is invalid"),
        (lambda: LoopConfig(train_freq=0), r"train_freq=0 is invalid"),
        (lambda: small(num_seeds=0), r"num_seeds=0 is invalid"),
        (lambda: small(first_seed=-1), r"first_seed=-1 is invalid.*>= 0"),
    ],
)
def test_bad_input_is_rejected_before_compute(make, match):
    with pytest.raises(ValueError, match=match):
        cfg = make()
        train(cfg, progress=False)


def test_wrong_types_are_type_errors():
    with pytest.raises(TypeError, match=r"num_seeds=2.5 must be an int"):
        small(num_seeds=2.5)


def test_cli_reports_errors_cleanly(capsys):
    assert cli.main(["train", "--replay.gamma", "1.5"]) == 2
    assert "gamma=1.5 is invalid" in capsys.readouterr().err
    assert cli.main(["train", "--preset", "lunar"]) == 2
    assert "Did you mean 'lunarlander'" in capsys.readouterr().err
    assert cli.main(["fly"]) == 2


@pytest.mark.parametrize(
    "env_id, what", [("jaxdqn-test/NanObs-v0", "observation"), ("jaxdqn-test/NanReward-v0", "reward")]
)
def test_non_finite_env_output_stops_the_run(env_id, what):
    with pytest.raises(NonFiniteError, match=rf"non-finite {what} at env step 5 in seed 0"):
        train(small(env_id=env_id, num_envs=1), progress=False)


@pytest.mark.slow
def test_cartpole_fast_learns_within_50k_steps():
    cfg = dataclasses.replace(get_preset("cartpole-fast"), num_seeds=2, seed=1)
    assert cfg.total_steps <= 50_000
    summary = train(cfg, progress=False).summary
    assert all(r >= 195 for r in summary["final_eval_return"]), summary["final_eval_return"]


@pytest.mark.slow
def test_cartpole_per_learns_within_50k_steps():
    cfg = dataclasses.replace(get_preset("cartpole-per"), num_seeds=2, seed=1)
    assert cfg.total_steps <= 50_000 and cfg.replay.prioritized
    summary = train(cfg, progress=False).summary
    assert all(r >= 195 for r in summary["final_eval_return"]), summary["final_eval_return"]


@pytest.mark.slow
def test_minatar_preset_trains_on_bool_grids_with_the_minatar_cnn(tmp_path):
    preset = get_preset("minatar")
    assert (preset.replay.batch_size, preset.replay.capacity, preset.agent.target_update_period) == (32, 100_000, 1000)
    assert preset.loop.train_freq == 1 and preset.loop.learning_starts == 5_000
    assert preset.explore.exploration_fraction * preset.schedule_horizon == 100_000 and preset.explore.end_e == 0.1
    assert preset.optim.name == "rmsprop" and preset.optim.learning_rate == 2.5e-4
    cfg = dataclasses.replace(
        preset,
        num_seeds=2,
        total_steps=1500,
        out=str(tmp_path),
        replay=dataclasses.replace(preset.replay, capacity=2000),
        loop=dataclasses.replace(preset.loop, learning_starts=500, log_every=500, eval_every=0, eval_episodes=2),
    )
    result = train(cfg, progress=False)
    assert result.state.replay.obs.dtype == np.bool_ and result.state.replay.obs.shape[-3:] == (10, 10, 4)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert {r["step"] for r in rows if "loss" in r} == {1000, 1500}
    assert len(result.summary["final_eval_return"]) == 2


@pytest.mark.parametrize("prioritized", [False, True], ids=["uniform", "prioritized"])
def test_a_run_compiles_its_update_and_evaluation_once_while_it_starts(caplog, prioritized):
    cfg = small(replay=ReplayConfig(capacity=100, batch_size=16, prioritized=prioritized))
    with logs_compiles_in_every_thread(), caplog.at_level(logging.WARNING):
        train(cfg, progress=False)
    for name in ("learn", "greedy_member"):  # a second compile would mean the shapes ahead were wrong
        assert [r.threadName for r in compile_records(caplog, name)] == [core_lib.COMPILE_AHEAD_THREAD], name


def test_replay_bytes_follow_the_storage_formula():
    # per row: obs (1 float32) + the info record (action, reward, flags: 3 float32); per seed: the cursor
    uniform = train(small(replay=ReplayConfig(capacity=100, batch_size=16)), progress=False).summary
    assert uniform["replay_bytes"] == 2 * (100 * 2 * (4 + 3 * 4) + 4)
    per = train(small(replay=ReplayConfig(capacity=100, batch_size=16, prioritized=True)), progress=False).summary
    tree = sum_tree.init(100 * 2).nodes.nbytes  # float32 nodes of the 16-ary tree over 200 leaves
    assert per["replay_bytes"] == uniform["replay_bytes"] + 2 * (tree + 4 + 4)  # + max priority, synced count


def test_a_replay_smaller_than_a_training_period_is_written_as_its_stage_fills():
    cfg = small(
        num_envs=1,
        total_steps=200,
        replay=ReplayConfig(capacity=4, batch_size=4),
        loop=LoopConfig(learning_starts=16, train_freq=10, log_every=100, eval_every=0, eval_episodes=1),
    )
    state = train(cfg, progress=False).state
    assert int(state.replay.count[0]) == 200  # every step written, in writes of at most 4 rows
    assert int(state.agent.step[0]) == 200 // 10 - 16 // 10  # updates at steps 20, 30, ..., 200


def test_cli_keeps_compiled_programs_in_its_cache_folder(tmp_path):
    cache = tmp_path / "xla"
    flags = [
        "--total-steps",
        "400",
        "--replay.batch-size",
        "32",
        "--loop.learning-starts",
        "200",
        "--loop.eval-episodes",
        "1",
    ]
    env = {**os.environ, "JAXDQN_COMPILATION_CACHE": str(cache)}
    done = subprocess.run(
        [sys.executable, "-m", "jaxdqn.cli", "train", *flags], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert any(entry.name.startswith("jit_learn-") for entry in cache.iterdir())  # the update program


def test_compilation_cache_can_be_turned_off_and_leaves_jaxs_own_folder(tmp_path, monkeypatch):
    import jax

    monkeypatch.setenv("JAXDQN_COMPILATION_CACHE", "off")
    cli.use_compilation_cache()
    assert jax.config.jax_compilation_cache_dir is None
    monkeypatch.setenv("JAXDQN_COMPILATION_CACHE", str(tmp_path / "ours"))
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "theirs"))
    try:
        cli.use_compilation_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "theirs")
    finally:
        jax.config.update("jax_compilation_cache_dir", None)


@pytest.mark.parametrize("spread_value", [1.0, float("nan")], ids=["finite", "nan"])
def test_the_loop_logs_and_checks_whatever_metrics_the_agent_returns(monkeypatch, tmp_path, spread_value):
    from jaxdqn import builder

    real = builder.make_agent

    def renamed(*args, **kwargs):
        agent = real(*args, **kwargs)

        def update(state, batch, weights, *flags):  # the flags as the step cycle passes them
            state, td, metrics = agent.update(state, batch, weights, *flags)
            return state, td, {"objective": metrics["loss"], "spread": metrics["q_max"] * 0 + spread_value}

        return agent._replace(update=update)

    monkeypatch.setattr(builder, "make_agent", renamed)
    cfg = dataclasses.replace(small(loop=LoopConfig(learning_starts=32, train_freq=4, log_every=50)), out=str(tmp_path))
    if spread_value != spread_value:
        with pytest.raises(NonFiniteError, match=r"non-finite training spread at env step 50 in seed 0"):
            train(cfg, progress=False)
        return
    train(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    logged = [r for r in rows if "objective" in r]
    assert logged and all(r["spread"] == 1.0 and r["td_nonfinite"] == 0 and "loss" not in r for r in logged)


@pytest.mark.parametrize("num_envs, train_freq, log_every", [(1, 1, 7), (1, 4, 10), (3, 4, 10), (4, 1, 6), (2, 8, 8)])
def test_metrics_are_computed_for_the_last_update_before_each_log_row(num_envs, train_freq, log_every):
    """Simulate the loop's schedule: the update whose metrics each log row reports is the last one
    dispatched up to that row's vector step, and only such updates are flagged."""
    from jaxdqn.host.loop import crossings, metrics_logged

    learning_starts, flagged, reported, last = 5, set(), set(), None
    for it in range(200):
        before, step = it * num_envs, (it + 1) * num_envs
        if step > learning_starts:
            updates = crossings(max(before, learning_starts), step, train_freq)
            for u in range(updates):
                last = (it, u)
                if u == updates - 1 and metrics_logged(before, step, num_envs, train_freq, log_every):
                    flagged.add(last)
        if crossings(before, step, log_every) and last is not None:
            reported.add(last)
    assert reported and reported <= flagged
    assert len(flagged - reported) <= 1  # at most the last update, whose log row lies past the simulated steps


def test_logged_rows_carry_the_gradient_norm(tmp_path):
    cfg = dataclasses.replace(
        small(num_envs=3, loop=LoopConfig(learning_starts=32, train_freq=4, log_every=10)), out=str(tmp_path)
    )
    train(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    logged = [r for r in rows if "grad_norm" in r]
    assert len(logged) > 40 and all(r["grad_norm"] > 0 for r in logged)


def test_exploration_fraction_is_documented_and_applied_as_a_fraction_of_the_schedule_horizon(capsys):

    cli.main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert "Fraction of the schedule horizon (``schedule_steps``, or ``total_steps`` when that is unset)" in help_text
    cfg = small(total_steps=1_000, schedule_steps=10_000, explore=ExplorationConfig(exploration_fraction=0.5))
    core = build_core(cfg, num_actions=2, obs_shape=(1,))
    state = core.init(core_lib.member_keys(0, np.arange(cfg.num_seeds)), np.zeros(1, np.float32))
    _, _, epsilon, _ = core.exploration(state, 2_000)  # vector step 2,000 of the 2 envs: env step 4,000
    assert float(epsilon[0, 0]) > core.actor.hyperparameters["end_e"] + 0.05  # over total_steps: decayed


def test_a_run_samples_with_the_sampler_its_config_names(monkeypatch):
    from jaxdqn.replay import samplers

    drawn = []

    def counting_uniform(spec, state, key, batch_size, beta, gamma):
        drawn.append(batch_size)  # at trace time: the run's program calls this sampler
        return samplers.sample_uniform(spec, state, key, batch_size, beta, gamma)

    monkeypatch.setitem(samplers.SAMPLERS, "counting", samplers.Sampler(counting_uniform))
    result = train(small(replay=ReplayConfig(capacity=1000, batch_size=16, mode="counting")), progress=False)
    assert drawn and set(drawn) == {16} and result.state.replay.priority_nodes is None
    named = train(small(replay=ReplayConfig(capacity=1000, batch_size=16, mode="prioritized")), progress=False)
    assert named.state.replay.priority_nodes is not None  # the name alone makes it prioritised


def test_an_unknown_sampler_in_the_config_is_refused_before_training():
    with pytest.raises(ValueError, match=r"mode='newest' is unknown: choose one of \[.*'uniform'\]"):
        train(small(replay=ReplayConfig(capacity=1000, batch_size=16, mode="newest")), progress=False)
    with pytest.raises(ValueError, match="mode='' is invalid: name a sampler"):
        ReplayConfig(mode="")


def test_a_run_of_later_seeds_repeats_those_seeds_of_a_run_of_all_of_them(tmp_path):
    """``first_seed``: seed 1 trained alone is seed 1 of a 2-seed run, its key, envs, updates,
    evaluation episodes (their random actions too) and row labels; so one run's seeds may be
    trained as separate runs."""
    loop = LoopConfig(
        learning_starts=32, train_freq=4, log_every=100, eval_every=150, eval_episodes=2, eval_epsilon=0.3
    )
    both = train(small(loop=loop, out=str(tmp_path / "both")), progress=False)
    alone = train(small(loop=loop, num_seeds=1, first_seed=1, out=str(tmp_path / "alone")), progress=False)

    def rows(run, seed):
        lines = (tmp_path / run / "metrics.jsonl").read_text().splitlines()
        return [row for row in map(json.loads, lines) if row["seed"] == seed]

    assert rows("alone", 0) == [] and len(rows("alone", 1)) == len(rows("both", 1)) > 0
    for got, want in zip(rows("alone", 1), rows("both", 1)):
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_allclose(got[key], want[key], rtol=1e-5, err_msg=f"{key} at step {want['step']}")
    np.testing.assert_allclose(alone.summary["final_eval_return"], both.summary["final_eval_return"][1:])
    for got, want in zip(jax.tree.leaves(alone.state.agent.params), jax.tree.leaves(both.state.agent.params)):
        np.testing.assert_allclose(np.asarray(got)[0], np.asarray(want)[1], rtol=1e-5, atol=1e-7)
