"""The experiments of the Leiden DQN study on CartPole-v1 (``shared/references/003_*``, section
4), 5 seeds per setting, each experiment one ``jaxdqn sweep`` where its values are sweepable
(``jaxdqn.config.SWEEPABLE``) and one ``jaxdqn train`` per setting where they change the program.

Every setting is the base below with one thing changed; the base is the ``cartpole`` preset
(CleanRL's DQN: 120-84 MLP, Adam, batch 128, buffer 10k, an update every 10 steps, a target
sync every 50 updates = 500 env steps) with the study's annealed epsilon (0.99 -> 0.01 over 50% of the run),
Adam at 1e-3 (the middle of the study's three rates) and 100k env steps per seed (the study ran
2,500 episodes, up to 1.25M steps), evaluated greedily (10 episodes) every 10k steps.

- ``lr``: learning rate 0.1 / 0.01 / 0.001 (one sweep);
- ``architecture``: hidden layers [512] / [512, 256] / [512, 256, 256];
- ``exploration``: annealed epsilon and the count-based bonus (one sweep over ``count_beta``
  0 / 0.1), annealed softmax (T 0.99 -> 0.01 over 50%), value noise (eta 1 -> 0.01 over 50%);
- ``target``: a target sync every 100 / 1000 / 5000 env steps (10 / 100 / 500 updates; one sweep);
- ``train_freq``: an update every 3 / 5 / 10 env steps, the target period held at 5,000 env steps
  (the study's middle-to-slow setting; the base syncs every 500);
- ``ablation``: DQN, DQN-TN (``--agent.no-target-network``), DQN-ER (``--replay.mode latest``:
  each update on the newest 128 transitions), DQN-TN-ER;
- ``variants``: DQN, Double, Dueling, Double + Dueling.

Runs go to ``runs/study/EXPERIMENT/NAME`` (a finished run is kept, so the script can be stopped
and started again); then one figure per experiment, ``plots/study_EXPERIMENT.png`` (``jaxdqn
plot``: return against env steps, mean over seeds with a 95% bootstrap band, one line per
setting), and one table per experiment: final greedy return and the area under the eval curve
per env step (mean, IQM, 95% CI of the mean over seeds).

    pip install -e ".[bench]"
    python benchmarks/study_cartpole.py [--experiments lr ablation ...] [--plot-only]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from jaxdqn.host.metrics import area_under_curve, bootstrap_ci, iqm
from jaxdqn.host.runs import load_curves
from jaxdqn.host.sweeps import setting_label

ROOT = Path("runs/study")
PLOTS = Path(__file__).parent / "plots"
SEEDS = 5
BASE = [
    "--preset", "cartpole", "--total-steps", "100000", "--num-seeds", str(SEEDS),
    "--optim.learning-rate", "1e-3", "--explore.start-e", "0.99", "--explore.end-e", "0.01",
    "--explore.exploration-fraction", "0.5", "--loop.eval-every", "10000",
]  # fmt: skip
SOFTMAX = ["--explore.policy", "boltzmann", "--explore.start-temperature", "0.99", "--explore.end-temperature", "0.01"]
VALUE_NOISE = ["--explore.policy", "value-noise", "--explore.start-eta", "1.0", "--explore.end-eta", "0.01"]


def hidden(*sizes: int) -> list[str]:
    return ["--network.hidden-sizes", *map(str, sizes)]


def every(steps: int) -> list[str]:
    """An update every ``steps`` env steps, the target synced every 5,000 env steps."""
    return ["--loop.train-freq", str(steps), "--agent.target-update-period", str(round(5000 / steps))]


ARCHITECTURES = [(512,), (512, 256), (512, 256, 256)]
# experiment -> [(run name, command, flags)]; a sweep's flags end with its --grid
EXPERIMENTS = {
    "lr": [("lr", "sweep", ["--grid", "lr=0.1,0.01,0.001"])],
    "architecture": [(f"hidden-{'-'.join(map(str, h))}", "train", hidden(*h)) for h in ARCHITECTURES],
    "exploration": [
        ("epsilon-and-count", "sweep", ["--grid", "count_beta=0,0.1"]),
        ("softmax", "train", SOFTMAX),
        ("value-noise", "train", VALUE_NOISE),
    ],
    "target": [("target", "sweep", ["--grid", "target_update_period=10,100,500"])],
    "train_freq": [(f"every-{n}", "train", every(n)) for n in (3, 5, 10)],
    "ablation": [
        ("DQN", "train", []),
        ("DQN-TN", "train", ["--agent.no-target-network"]),
        ("DQN-ER", "train", ["--replay.mode", "latest"]),
        ("DQN-TN-ER", "train", ["--agent.no-target-network", "--replay.mode", "latest"]),
    ],
    "variants": [
        ("DQN", "train", []),
        ("Double", "train", ["--agent.double"]),
        ("Dueling", "train", ["--network.dueling"]),
        ("Double+Dueling", "train", ["--agent.double", "--network.dueling"]),
    ],
}
# what the study reported for each experiment, in its words (section 4)
STUDY_SAYS = {
    "lr": "0.1 flat (no learning); 0.01 best (rises steadily); 0.001 rises, then declines.",
    "architecture": "the single [512] layer best, ahead of [512, 256] and [512, 256, 256].",
    "exploration": "annealed epsilon and count-based best; value noise good; annealed softmax the worst.",
    "target": "100 learns fastest, then declines; 1000 steady; 5000 slowest and lowest.",
    "train_freq": "3 fastest, then declines; 5 and 10 stable, 5 the best balance.",
    "ablation": "DQN best; DQN-TN poor; DQN-ER the worst; DQN-TN-ER poor.",
    "variants": "all learn; Double, Dueling and both faster than DQN, Double + Dueling fastest early.",
}


def run_dir(experiment: str, name: str, command: str, flags: list[str]) -> Path:
    """``ROOT/EXPERIMENT/NAME``, or ``ROOT/base`` for the base itself (which the ablation and the
    variants both hold: it runs once)."""
    return ROOT / "base" if command == "train" and not flags else ROOT / experiment / name


def run(experiment: str, name: str, command: str, flags: list[str]) -> Path:
    """``jaxdqn COMMAND`` of one setting into its ``run_dir``, unless it finished."""
    out = run_dir(experiment, name, command, flags)
    if (out / "summary.json").exists():
        return out
    if out.exists():  # an interrupted run: start it again
        shutil.rmtree(out)
    cmd = ["jaxdqn", command, *BASE, "--out", str(out), *flags]
    print("$", " ".join(cmd), flush=True)
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    print(f"  {time.perf_counter() - start:.0f} s", flush=True)
    return out


def lines(experiment: str) -> list[tuple[str, Path, int | None]]:
    """``(label, run, setting)`` of every line of an experiment (a sweep gives one per setting)."""
    found = []
    for name, command, flags in EXPERIMENTS[experiment]:
        out = run_dir(experiment, name, command, flags)
        sweep = out / "sweep.json"
        if sweep.exists():
            for k, values in enumerate(json.loads(sweep.read_text())["settings"]):
                found.append((setting_label(values), out, k))
        else:
            found.append((name, out, None))
    return found


def final_returns(out: Path, setting: int | None) -> np.ndarray:
    summary = json.loads((out / "summary.json").read_text())
    if setting is None:
        return np.asarray(summary["final_eval_return"])
    return np.asarray([m["final_eval_return"] for m in summary["members"] if m["setting"] == setting])


def statistics(values: np.ndarray) -> str:
    lo, hi = bootstrap_ci(values)
    return f"{values.mean():.1f} | {iqm(values):.1f} | {lo:.1f} - {hi:.1f}"


def table(experiment: str) -> str:
    rows = [
        "| setting | final (mean) | final (IQM) | final 95% CI | AUC (mean) | AUC (IQM) | AUC 95% CI |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, out, setting in lines(experiment):
        auc = area_under_curve(*load_curves(out, "eval_return", setting=setting))
        rows.append(f"| {label} | {statistics(final_returns(out, setting))} | {statistics(auc)} |")
    rows.append(f"\nThe study: {STUDY_SAYS[experiment]}")
    return "\n".join(rows)


def plot(experiment: str) -> None:
    """``jaxdqn plot`` of the experiment's runs (a sweep draws one line per setting)."""
    runs = [str(run_dir(experiment, *entry)) for entry in EXPERIMENTS[experiment]]
    names = [name for name, _, _ in EXPERIMENTS[experiment]]
    cmd = ["jaxdqn", "plot", *runs, "--out", str(PLOTS / f"study_{experiment}.png"), "--labels", *names]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS), choices=list(EXPERIMENTS))
    parser.add_argument("--plot-only", action="store_true", help="tables and figures of the finished runs")
    args = parser.parse_args()
    start = time.perf_counter()
    if not args.plot_only:
        for experiment in args.experiments:
            for name, command, flags in EXPERIMENTS[experiment]:
                run(experiment, name, command, flags)
        print(f"\nwall time of the study: {time.perf_counter() - start:.0f} s\n")
    for experiment in args.experiments:
        plot(experiment)
        print(f"### {experiment}\n\n{table(experiment)}\n")


if __name__ == "__main__":
    main()
