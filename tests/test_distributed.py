"""Multi-host runs: processes joined by jax.distributed on this machine repeat a one-process run."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxdqn.cli import main
from jaxdqn.host import distributed
from jaxdqn.host.evaluation import evaluate_run
from jaxdqn.host.training import label_members

FLAGS = [
    "--env-id",
    "CartPole-v1",
    "--num-seeds",
    "2",
    "--num-envs",
    "1",
    "--total-steps",
    "3000",
    "--replay.capacity",
    "2000",
    "--replay.batch-size",
    "32",
    "--loop.learning-starts",
    "500",
    "--loop.train-freq",
    "4",
    "--loop.log-every",
    "500",
    "--loop.eval-every",
    "1000",
    "--loop.eval-episodes",
    "1",
]  # fmt: skip  (2 envs per vector env: gymnasium's SyncVectorEnv, seeded env by env)
ENV = {**os.environ, "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def jaxdqn(logs, *args: str, processes: int = 1) -> None:
    """``jaxdqn ARGS`` as one process, or as ``processes`` processes joined on a local port;
    their output goes to files in ``logs`` (a pipe left unread would stall a process)."""
    cmd = [sys.executable, "-m", "jaxdqn.cli", *args]
    join = ["--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", str(processes)]
    logs.mkdir(exist_ok=True)
    children = []
    for p in range(processes):
        log = logs / f"{len(list(logs.iterdir()))}.log"
        with open(log, "w") as file:
            flags = [*join, "--process-id", str(p)] if processes > 1 else []
            children.append((subprocess.Popen([*cmd, *flags], env=ENV, stdout=file, stderr=subprocess.STDOUT), log))
    for child, log in children:
        assert child.wait(timeout=300) == 0, log.read_text()[-3000:]


def rows_by_seed(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return sorted(rows, key=lambda r: (r["seed"], r["step"], sorted(r)))


@pytest.mark.slow
def test_two_processes_repeat_the_one_process_run_and_resume_together(tmp_path):
    logs = tmp_path / "logs"
    jaxdqn(logs, "train", *FLAGS, "--out", str(tmp_path / "one"))
    first_part = ["--total-steps", "2000", "--schedule-steps", "3000"]  # the schedules of the 3000-step run
    jaxdqn(logs, "train", *FLAGS, *first_part, "--out", str(tmp_path / "two"), processes=2)
    assert sorted(p.name for p in (tmp_path / "two").glob("process-*")) == ["process-0", "process-1"]
    jaxdqn(logs, "train", "--resume", str(tmp_path / "two"), "--total-steps", "3000", processes=2)

    one, two = rows_by_seed(tmp_path / "one"), rows_by_seed(tmp_path / "two")
    assert {r["seed"] for r in two} == {0, 1}, "rows carry the seeds' indices in the whole run"
    assert [(r["seed"], r["step"], sorted(r)) for r in one] == [(r["seed"], r["step"], sorted(r)) for r in two]
    for a, b in zip(one, two):
        for key in a:
            np.testing.assert_allclose(b[key], a[key], rtol=1e-4, atol=1e-6, err_msg=f"{key} at {a['step']}")
    s_one = json.loads((tmp_path / "one" / "summary.json").read_text())
    s_two = json.loads((tmp_path / "two" / "summary.json").read_text())
    np.testing.assert_allclose(s_two["final_eval_return"], s_one["final_eval_return"])
    assert s_two["num_seeds"] == 2 and s_two["replay_bytes"] == s_one["replay_bytes"]
    # one checkpoint of the whole run, which one process evaluates seed by seed
    evaluated = [evaluate_run(tmp_path / run, episodes=2, seed=3)["returns"] for run in ("one", "two")]
    np.testing.assert_allclose(evaluated[1], evaluated[0])


def episodes_of(run_dir, seeds):
    """``{seed: [(step, return, length), ...]}`` of the episodes in a run's metrics."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in rows if "episodic_return" in r]
    return {
        s: [(r["step"], r["episodic_return"], r["episodic_length"]) for r in episodes if r["seed"] == s] for s in seeds
    }


@pytest.mark.slow
def test_a_seeds_env_stream_does_not_depend_on_the_seeds_beside_it(tmp_path):
    """The default cartpole preset runs its 8 envs in one numpy-vectorised CartPole: seed i's
    warm-up episodes must still be those of seed i in a 2-seed run (2 gym.make envs) and in
    each process of a 2-process run."""
    logs = tmp_path / "logs"
    # the preset's first 10k steps (learning starts after them), with its 500k-step schedules
    warm_up = ["--preset", "cartpole", "--total-steps", "10000", "--schedule-steps", "500000"]
    jaxdqn(logs, "train", *warm_up, "--out", str(tmp_path / "eight"))
    jaxdqn(logs, "train", *warm_up, "--num-seeds", "2", "--out", str(tmp_path / "two"))
    jaxdqn(logs, "train", *warm_up, "--out", str(tmp_path / "split"), processes=2)
    eight = episodes_of(tmp_path / "eight", range(8))
    assert all(len(eight[s]) >= 300 for s in range(8))  # ~22 steps per episode of random actions
    assert eight[0] != eight[1]
    two = episodes_of(tmp_path / "two", range(2))
    assert two == {s: eight[s] for s in range(2)}
    assert episodes_of(tmp_path / "split", range(8)) == eight


def test_seeds_must_split_evenly_over_the_processes(monkeypatch):
    monkeypatch.setattr(jax, "process_count", lambda: 3)
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    assert distributed.seed_block(6) == (2, 2)
    with pytest.raises(ValueError, match=r"num_seeds=4 cannot be split evenly over 3 processes"):
        distributed.seed_block(4)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--coordinator", "127.0.0.1:1234"], "needs all of --coordinator HOST:PORT --num-processes N --process-id I"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "coordinator='nohost' is invalid"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "process_id=2 is invalid"),
    ],
)
def test_bad_multi_host_flags_are_refused_before_joining(args, message, capsys):
    assert main(["train", *args]) == 2
    assert message in capsys.readouterr().err


def test_members_of_all_processes_are_put_back_in_setting_major_order():
    # 2 processes x (2 settings x 2 seeds each): process p holds seeds 2p, 2p + 1 of each setting
    per_process = np.array([[0, 1, 4, 5], [2, 3, 6, 7]])  # the values are the run's member indices
    np.testing.assert_array_equal(distributed.setting_major(per_process, groups=2), np.arange(8))
    params = np.stack([per_process * 10, per_process * 10 + 1], axis=-1)  # [P, K * S_p, 2]
    np.testing.assert_array_equal(distributed.setting_major(params, groups=2)[:, 0], np.arange(8) * 10)
    rows = label_members([{"seed": 3, "step": 1}], num_seeds=2, first_seed=2, is_sweep=True)
    assert rows == [{"seed": 3, "setting": 1, "step": 1}]
