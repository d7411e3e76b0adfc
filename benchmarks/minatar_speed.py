"""Training speed on MinAtar against the MinAtar paper's own DQN, in one invocation.

The peer is ``examples/dqn.py`` of the MinAtar repository (Young & Tian 2019; PyTorch, the same
network, batch 32, an update every frame after a 5,000-frame replay start, RMSProp), run for
``--frames`` frames with ``torch.set_num_threads(--torch-threads)``; its own file, fetched
separately, is passed with ``--dqn-py``. jaxdqn runs ``jaxdqn train --preset minatar`` for the same
frames per seed at each ``--seeds`` S (full training loop, learning included, compilation
included, each in a fresh process). Prints frames per second (seed-steps per second for jaxdqn:
every seed's frames) and each jaxdqn figure over the peer's; rounds alternate the two, and
``--pause-pid`` stops a background process (SIGSTOP) while timing, as a campaign cell is paused.

    pip install torch==2.13.0 -e ".[minatar]"
    python benchmarks/minatar_speed.py --dqn-py PATH/TO/MinAtar/examples/dqn.py [--game breakout]
        [--frames 20000] [--seeds 1 8] [--rounds 2] [--acting host device]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import textwrap
from contextlib import contextmanager
from pathlib import Path

GAME_IDS = {"breakout": "Breakout-v1", "space_invaders": "SpaceInvaders-v1", "asterix": "Asterix-v1"}
GAME_IDS |= {"freeway": "Freeway-v1", "seaquest": "Seaquest-v1"}

PEER = textwrap.dedent(
    """
    import importlib.util, os, sys, tempfile, time
    import torch
    torch.set_num_threads(int(sys.argv[4]))
    spec = importlib.util.spec_from_file_location("minatar_dqn", sys.argv[1])
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.NUM_FRAMES = int(sys.argv[3])
    from minatar import Environment
    env = Environment(sys.argv[2])
    start = time.perf_counter()
    module.dqn(env, False, False, os.path.join(tempfile.mkdtemp(), "out"))
    print(int(sys.argv[3]) / (time.perf_counter() - start))
    """
)


def peer_fps(dqn_py: Path, game: str, frames: int, threads: int) -> float:
    """Frames per second of the paper's ``dqn.py`` on ``game`` for ``frames`` frames."""
    done = subprocess.run(
        [sys.executable, "-c", PEER, str(dqn_py), game, str(frames), str(threads)],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(done.stdout.strip().splitlines()[-1])


def jaxdqn_sps(game: str, frames: int, num_seeds: int, acting: str) -> float:
    """``summary.json``'s SPS of ``jaxdqn train --preset minatar`` (every seed's frames per second)."""
    with tempfile.TemporaryDirectory() as out:
        command = ["jaxdqn", "train", "--preset", "minatar", "--env-id", f"MinAtar/{GAME_IDS[game]}"]
        command += ["--num-seeds", str(num_seeds), "--total-steps", str(frames), "--out", out]
        command += ["--loop.eval-every", "0", "--loop.eval-episodes", "1", "--checkpoint-every", "0"]
        command += [] if acting == "host" else ["--loop.no-host-acting"]
        subprocess.run(command, capture_output=True, text=True, check=True)
        return json.loads((Path(out) / "summary.json").read_text())["sps"]


@contextmanager
def paused(pid: int | None):
    """SIGSTOP ``pid`` for the block (a background job must not share the cores with a timing)."""
    if pid:
        os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        if pid:
            os.kill(pid, signal.SIGCONT)


def main() -> None:
    here = Path(__file__).resolve().parent  # this folder's minatar.py would shadow the minatar package
    sys.path[:] = [entry for entry in sys.path if Path(entry or ".").resolve() != here]
    parser = argparse.ArgumentParser()
    parser.add_argument("--dqn-py", type=Path, required=True, help="MinAtar's examples/dqn.py")
    parser.add_argument("--game", default="breakout", choices=sorted(GAME_IDS))
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--torch-threads", type=int, default=2)
    parser.add_argument("--acting", nargs="+", choices=["host", "device"], default=["host"])
    parser.add_argument("--pause-pid", type=int, default=None, help="SIGSTOP this process while timing")
    args = parser.parse_args()
    machine = f"{platform.machine()}, Python {platform.python_version()}"
    print(f"# MinAtar {args.game}, {args.frames:,} frames per seed; {machine}")
    print("| round | run | seeds | frames/s (all seeds) | x the paper's dqn.py |")
    print("|---|---|---|---|---|")
    with paused(args.pause_pid):
        for number in range(1, args.rounds + 1):
            peer = peer_fps(args.dqn_py, args.game, args.frames, args.torch_threads)
            print(
                f"| {number} | MinAtar's dqn.py, torch {args.torch_threads} threads | 1 | {peer:,.1f} | 1.00 |",
                flush=True,
            )
            for acting in args.acting:
                for num_seeds in args.seeds:
                    sps = jaxdqn_sps(args.game, args.frames, num_seeds, acting)
                    run = f"jaxdqn `minatar`, {acting} acting"
                    print(f"| {number} | {run} | {num_seeds} | {sps:,.1f} | {sps / peer:.2f} |", flush=True)


if __name__ == "__main__":
    main()
