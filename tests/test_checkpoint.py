"""Checkpoints: bitwise round trips, exact resume in a fresh process, SIGKILL during saves, envs
that cannot be pickled, and the errors of resuming."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import envs_for_tests
import jax
import numpy as np
import pytest
from envs_for_tests import counting_config
from flat import flat

from jaxdqn import cli
from jaxdqn.builder import build_core
from jaxdqn.config import ExplorationConfig, LoopConfig, NetworkConfig, ReplayConfig
from jaxdqn.core import seed_keys
from jaxdqn.host.checkpoint import RunCheckpoints, checkpoint_dir, is_key
from jaxdqn.host.loop import LoopState
from jaxdqn.host.training import resume, train
from jaxdqn.kernels.layout import RESET

envs_for_tests.register()

SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
QUIET = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}


def cli_process(args, **popen) -> subprocess.Popen:
    """``jaxdqn ARGS`` in a fresh process under the single-thread XLA flags."""
    env = {**os.environ, "XLA_FLAGS": SINGLE_THREAD}
    return subprocess.Popen([sys.executable, "-m", "jaxdqn.cli", *args], env=env, **popen)


def run_cli(args) -> None:
    process = cli_process(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, err = process.communicate(timeout=600)
    assert process.returncode == 0, err[-2000:]


def host_leaves(tree):
    return [np.asarray(jax.random.key_data(x) if is_key(x) else x) for x in jax.tree.leaves(tree)]


def test_every_leaf_round_trips_bit_for_bit(tmp_path):
    cfg = counting_config(replay=ReplayConfig(capacity=64, batch_size=16, n_step=2, prioritized=True))
    state = train(cfg, progress=False).state  # trained: every leaf has moved from its init value
    rng = np.random.default_rng(0)
    loop = LoopState(
        iteration=150,
        num_evals=3,
        obs=rng.normal(size=(2, 2, 1)).astype(np.float32),
        episode_return=rng.normal(size=(2, 2)),
        episode_length=np.array([[1, 2], [3, 4]]),
        resetting=np.array([[False, True], [False, False]]),
        noise=rng.uniform(size=(2, 256, 2, 2)).astype(np.float32),
        scheduled=rng.uniform(size=(2, 256)).astype(np.float32),
        metrics={"loss": np.array([0.5, 0.25], np.float32), "td_nonfinite": np.array([0, 1], np.int32)},
    )
    meta = {"step": 300, "metrics_bytes": 1234, "wall_s": 1.5, "envs": bytes(range(256))}
    checkpoints = RunCheckpoints(tmp_path)
    checkpoints.save(300, state, loop, meta, dataclasses.asdict(cfg))
    checkpoints.close()

    core = build_core(cfg, num_actions=2)
    template = core.init(seed_keys(99, cfg.num_seeds), np.zeros(1, np.float32))  # other keys than the run's
    reader = RunCheckpoints(tmp_path, create=False)
    restored = reader.restore(template)
    assert jax.tree.structure(restored.state) == jax.tree.structure(state)
    for got, want, like in zip(
        jax.tree.leaves(restored.state), jax.tree.leaves(state), jax.tree.leaves(template), strict=True
    ):
        assert got.dtype == want.dtype and got.sharding == like.sharding
        assert is_key(got) == is_key(want)
    for got, want in zip(host_leaves(restored.state), host_leaves(state), strict=True):
        np.testing.assert_array_equal(got, want)
    # the parts that matter most, named: keys, the sum tree and the priority bookkeeping
    np.testing.assert_array_equal(jax.random.key_data(restored.state.sample_key), jax.random.key_data(state.sample_key))
    np.testing.assert_array_equal(restored.state.replay.priorities.nodes, state.replay.priorities.nodes)
    assert np.asarray(state.replay.priorities.nodes).any() and float(state.replay.max_priority[0]) > 0
    assert restored.loop.iteration == 150 and restored.loop.num_evals == 3
    for field in ("obs", "episode_return", "episode_length", "resetting", "noise", "scheduled"):
        got, want = getattr(restored.loop, field), getattr(loop, field)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    assert {k: v.tolist() for k, v in restored.loop.metrics.items()} == {"loss": [0.5, 0.25], "td_nonfinite": [0, 1]}
    assert restored.meta == meta
    assert reader.restore_config(300) == json.loads(json.dumps(dataclasses.asdict(cfg)))
    np.testing.assert_array_equal(flat(reader.restore_params(300)), flat(state.agent.params))
    reader.close()


def test_resume_in_a_fresh_process_equals_the_uninterrupted_run(tmp_path):
    flags = ["--preset", "cartpole-per", "--num-seeds", "2", "--seed", "5", "--loop.learning-starts", "1000"]
    flags += ["--loop.log-every", "1000", "--loop.eval-every", "3000", "--loop.eval-episodes", "2"]
    flags += ["--checkpoint-every", "1500"]
    whole, halves = tmp_path / "whole", tmp_path / "halves"
    processes = [
        cli_process(["train", *flags, "--total-steps", "6000", "--out", str(whole)], **QUIET),
        cli_process(
            ["train", *flags, "--total-steps", "3000", "--schedule-steps", "6000", "--out", str(halves)], **QUIET
        ),
    ]
    for process in processes:  # the two runs share the machine's two cores
        assert process.wait(timeout=600) == 0
    run_cli(["train", "--resume", str(halves), "--total-steps", "6000"])

    assert (halves / "metrics.jsonl").read_bytes() == (whole / "metrics.jsonl").read_bytes()
    rows = [json.loads(line) for line in (whole / "metrics.jsonl").read_text().splitlines()]
    assert {r["step"] for r in rows if "loss" in r} == set(range(2000, 6001, 1000))  # updates start after 1000
    a, b = RunCheckpoints(whole, create=False), RunCheckpoints(halves, create=False)
    assert a.steps() == b.steps() == [4500, 6000]
    np.testing.assert_array_equal(flat(a.restore_params(6000)), flat(b.restore_params(6000)))
    a.close(), b.close()
    final = [json.loads((d / "summary.json").read_text())["final_eval_return"] for d in (whole, halves)]
    assert final[0] == final[1]


def saves_in_progress(run: Path) -> list[int]:
    """Steps whose save has begun but not completed (orbax writes STEP.orbax-checkpoint-tmp*)."""
    folder = checkpoint_dir(run)
    return [int(p.name.split(".")[0]) for p in folder.glob("*.orbax-checkpoint-tmp*")] if folder.is_dir() else []


def complete_steps(run: Path) -> list[int]:
    folder = checkpoint_dir(run)
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit()) if folder.is_dir() else []


@pytest.mark.slow
def test_sigkill_during_saves_leaves_a_checkpoint_that_resumes_exactly(tmp_path):
    run, whole = tmp_path / "run", tmp_path / "whole"
    # a large replay makes each save take a while, so that the kills land inside one
    flags = ["--env-id", "CartPole-v1", "--num-seeds", "2", "--total-steps", "1600", "--replay.capacity", "1000000"]
    flags += ["--replay.batch-size", "32", "--loop.learning-starts", "100", "--loop.log-every", "100"]
    flags += ["--loop.eval-every", "0", "--loop.eval-episodes", "1", "--checkpoint-every", "100"]
    uninterrupted = cli_process(["train", *flags, "--out", str(whole)], **QUIET)
    killed_inside_a_save = 0
    for attempt, delay in enumerate([0.0, 0.03, 0.1]):
        newest_before = max(complete_steps(run), default=0)
        args = ["train", *flags, "--out", str(run)] if attempt == 0 else ["train", "--resume", str(run)]
        process = cli_process(args, **QUIET)
        deadline = time.monotonic() + 300
        # wait for a save newer than every complete one, after at least one save has completed
        while not (complete_steps(run) and [s for s in saves_in_progress(run) if s > newest_before]):
            assert process.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.002)
        time.sleep(delay)
        inside = bool([s for s in saves_in_progress(run) if s > newest_before])
        process.send_signal(signal.SIGKILL)
        process.wait()
        killed_inside_a_save += inside
        checkpoints = RunCheckpoints(run, create=False)
        assert checkpoints.steps(), "a complete checkpoint survives the kill"
        checkpoints.close()
    assert killed_inside_a_save >= 1

    run_cli(["train", "--resume", str(run)])
    assert uninterrupted.wait(timeout=600) == 0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    logged = [(r["step"], r["seed"]) for r in rows if "loss" in r]
    assert sorted(logged) == [(step, seed) for step in range(200, 1601, 100) for seed in (0, 1)]  # once each
    # three kills later, the same rows and parameters as the run that was never stopped
    assert (run / "metrics.jsonl").read_bytes() == (whole / "metrics.jsonl").read_bytes()
    a, b = RunCheckpoints(run, create=False), RunCheckpoints(whole, create=False)
    np.testing.assert_array_equal(flat(a.restore_params(1600)), flat(b.restore_params(1600)))
    a.close(), b.close()


def test_envs_that_cannot_be_pickled_restart_their_episodes(tmp_path):
    cfg = counting_config(env_id="jaxdqn-test/CountingEzPickle-v0", out=str(tmp_path), checkpoint_every=100)
    train(dataclasses.replace(cfg, total_steps=200), progress=False)
    assert not [s for s in saves_in_progress(tmp_path)]
    with pytest.warns(UserWarning, match="restarts their episodes"):
        result = resume(tmp_path, total_steps=300, progress=False)
    replay = result.state.replay
    # the row of the last step before the stop (vector step 99) lost its successor: it is RESET,
    # and the next row starts a fresh episode
    assert np.all(np.asarray(replay.flags[:, 99]) & RESET) and np.all(np.asarray(replay.obs[:, 100]) == 0)
    assert envs_for_tests.check_counting_rows(replay, cfg.replay.capacity) > 100
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in rows) == 300
    assert all(1 <= r["episodic_length"] <= 4 for r in rows if "episodic_length" in r)


def test_checkpoints_keep_the_newest_and_the_end(tmp_path):
    cfg = counting_config(out=str(tmp_path), checkpoint_every=64, checkpoint_keep=2)
    train(cfg, progress=False)
    assert complete_steps(tmp_path) == [256, 300]


def test_resume_errors_name_the_problem(tmp_path, capsys):
    with pytest.raises(ValueError, match="has no checkpoints/ folder"):
        resume(tmp_path / "nothing")
    cfg = counting_config(out=str(tmp_path), loop=LoopConfig(learning_starts=32, log_every=100, eval_episodes=1))
    train(cfg, progress=False)
    with pytest.raises(ValueError, match="already holds checkpoints of a run; continue it with jaxdqn train --resume"):
        train(cfg, progress=False)
    with pytest.raises(ValueError, match=r"total_steps=300 leaves nothing to do: the run .* is at step 300"):
        resume(tmp_path)
    assert cli.main(["train", "--resume", str(tmp_path), "--num-seeds", "3"]) == 2
    assert "only --total-steps may be added (got --num-seeds 3)" in capsys.readouterr().err


def test_a_checkpoint_of_another_layout_is_refused_naming_the_fields(tmp_path, monkeypatch):
    from jaxdqn.host import checkpoint

    result = train(counting_config(out=str(tmp_path)), progress=False)

    @dataclasses.dataclass
    class OtherLoopState:  # as if the loop state had other fields in this version
        iteration: int
        pending_row: int

    monkeypatch.setattr(checkpoint, "LoopState", OtherLoopState)
    reader = RunCheckpoints(tmp_path, create=False)
    try:
        with pytest.raises(
            ValueError,
            match=r"checkpoint 300 .* holds a loop with fields \[.*'resetting'.*\], but this "
            r"version of jaxdqn has \['iteration', 'pending_row'\]: written by another version",
        ):
            reader.restore(result.state)
    finally:
        reader.close()


def test_a_checkpoint_of_flat_parameters_is_refused_naming_the_version_that_wrote_it(tmp_path):
    cfg = counting_config()
    state = train(cfg, progress=False).state
    as_0_1_0 = lambda tree: jax.numpy.asarray(flat(tree))  # jaxdqn 0.1.0 kept one [S, P] vector
    agent = state.agent
    old = state._replace(
        agent=agent._replace(params=as_0_1_0(agent.params), target_params=as_0_1_0(agent.target_params)),
        acting_params=as_0_1_0(state.acting_params),
    )
    loop = LoopState(
        iteration=150,
        num_evals=0,
        obs=np.zeros((2, 2, 1), np.float32),
        episode_return=np.zeros((2, 2)),
        episode_length=np.zeros((2, 2), np.int64),
        resetting=np.zeros((2, 2), bool),
        noise=np.zeros((2, 256, 2, 2), np.float32),
        scheduled=np.zeros((2, 256), np.float32),
        metrics={},
    )
    checkpoints = RunCheckpoints(tmp_path)
    checkpoints.save(300, old, loop, {"step": 300}, dataclasses.asdict(cfg))
    checkpoints.close()
    reader = RunCheckpoints(tmp_path, create=False)
    message = r"checkpoint 300 .* holds its parameters as one flat vector per member: written by jaxdqn 0.1.0"
    try:
        with pytest.raises(ValueError, match=message):
            reader.restore(state)
        with pytest.raises(ValueError, match=message + r".* Resume or evaluate it with jaxdqn 0.1.0"):
            reader.restore_params(300)
    finally:
        reader.close()


class AgentState020(NamedTuple):  # jaxdqn 0.2.0's: every hyperparameter in one packed vector
    params: Any
    target_params: Any
    opt_state: Any
    step: Any
    key: Any
    hyper: Any


class TrainState020(NamedTuple):
    agent: Any
    replay: Any
    noise_key: Any
    sample_key: Any
    pending_td: Any
    hyper: Any
    acting_params: Any


def test_a_checkpoint_of_packed_hyperparameters_is_refused_naming_its_version_and_still_evaluates(tmp_path):
    cfg = counting_config()
    state = train(cfg, progress=False).state
    members, vector = state.agent.step.shape[0], jax.numpy.zeros((cfg.num_seeds, 16), jax.numpy.float32)
    agent = state.agent
    old_agent = AgentState020(agent.params, agent.target_params, agent.opt_state, agent.step, agent.key, vector)
    old = TrainState020(
        old_agent, state.replay, state.noise_key, state.sample_key, state.pending_td, vector, state.acting_params
    )
    loop = LoopState(
        iteration=150,
        num_evals=0,
        obs=np.zeros((members, 2, 1), np.float32),
        episode_return=np.zeros((members, 2)),
        episode_length=np.zeros((members, 2), np.int64),
        resetting=np.zeros((members, 2), bool),
        noise=np.zeros((members, 256, 2, 2), np.float32),
        scheduled=np.zeros((members, 256), np.float32),
        metrics={},
    )
    checkpoints = RunCheckpoints(tmp_path)
    checkpoints.save(300, old, loop, {"step": 300}, dataclasses.asdict(cfg))
    checkpoints.close()
    reader = RunCheckpoints(tmp_path, create=False)
    try:
        with pytest.raises(
            ValueError,
            match=r"checkpoint 300 .* holds every member's hyperparameters packed in one vector: written by jaxdqn "
            r"0.2.0; this version \(0.3.0 on\) keeps them with the pieces that read them .* Resume it with "
            r"jaxdqn 0.2.0",
        ):
            reader.restore(state)
        np.testing.assert_array_equal(flat(reader.restore_params(300)), flat(state.agent.params))  # eval reads it
    finally:
        reader.close()


def test_a_checkpoint_of_the_earlier_loop_layout_resumes(tmp_path, monkeypatch):
    """Checkpoints written before the actor seam saved the block's scheduled values as
    ``epsilon`` (``loop.RENAMED_FIELDS``)."""
    from jaxdqn.host import loop as loop_module

    cfg = counting_config(out=str(tmp_path / "run"), checkpoint_every=150)
    to_tree = loop_module.LoopState.to_tree

    def earlier_layout(self):
        tree = to_tree(self)
        tree["epsilon"] = tree.pop("scheduled")
        return tree

    monkeypatch.setattr(loop_module.LoopState, "to_tree", earlier_layout)
    train(dataclasses.replace(cfg, total_steps=150), progress=False)
    monkeypatch.undo()
    reader = RunCheckpoints(tmp_path / "run", create=False)
    step = reader.pick(None)
    assert "epsilon" in reader.manager.item_metadata(step)["loop"].tree
    reader.close()
    resumed = resume(tmp_path / "run", total_steps=300, progress=False)
    assert resumed.summary["total_steps"] == 300


@pytest.mark.slow
def test_a_noisy_distributional_run_resumes_bit_for_bit(tmp_path):
    """Resumed mid-block (the checkpoint at 150 steps falls inside the first block of network
    noise), a Rainbow-style run continues exactly as the run that was never interrupted."""
    network = NetworkConfig(hidden_sizes=(16,), distributional=True, num_atoms=11, v_min=-5.0, v_max=5.0, noisy=True)
    cfg = counting_config(
        network=network,
        explore=ExplorationConfig(),  # epsilon 0: the noisy layers choose
        replay=ReplayConfig(capacity=1000, batch_size=16, prioritized=True),
        loop=LoopConfig(learning_starts=32, train_freq=4, log_every=100, eval_every=150, eval_episodes=2),
    )
    whole = train(dataclasses.replace(cfg, out=str(tmp_path / "whole")), progress=False)
    halves = dataclasses.replace(cfg, out=str(tmp_path / "halves"), total_steps=150, schedule_steps=300)
    train(halves, progress=False)
    loop = RunCheckpoints(tmp_path / "halves", create=False)
    restored = loop.restore(build_core(cfg, 2, obs_shape=(1,)).init(seed_keys(0, 2), np.zeros(1, np.float32)))
    loop.close()
    assert restored.loop.network_noise is not None and restored.loop.iteration % 256 != 0  # mid-block
    resumed = resume(tmp_path / "halves", total_steps=300, progress=False)
    np.testing.assert_array_equal(flat(resumed.state.agent.params), flat(whole.state.agent.params))
    np.testing.assert_array_equal(np.asarray(resumed.state.replay.action), np.asarray(whole.state.replay.action))
    assert (tmp_path / "halves" / "metrics.jsonl").read_bytes() == (tmp_path / "whole" / "metrics.jsonl").read_bytes()
