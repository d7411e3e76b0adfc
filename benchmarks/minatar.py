"""The MinAtar campaign: 5 games x {``minatar``, ``rainbow-minatar``}, 4 seeds x 1M steps per cell.

A cell is one (game, preset) pair, trained as one ``jaxdqn train`` process of 4 seeds into
``ROOT/PRESET/GAME`` (default ``runs/minatar``), evaluated every 50k steps (epsilon 0.05, 10
episodes per seed). It checkpoints, so a cell stopped within a session continues where it
stopped. A finished cell writes ``benchmarks/results/minatar/GAME-PRESET.json`` (a few KB: the
final evaluation per seed, the evaluation and training-return curves per seed, wall time, SPS,
the commit, the machine, MinAtar's version and the learning settings), which is committed as
soon as it exists: run folders do not outlive a session, the JSON files are the campaign's
results. A cell is stale once the settings its preset resolves to differ from the recorded ones
(a preset changed): the report marks it and ``--next`` reruns it after the missing cells.

    pip install -e ".[bench,minatar]"
    python benchmarks/minatar.py --cell Breakout-v1 minatar   # one cell (continues its run folder)
    python benchmarks/minatar.py --cell Breakout-v1 minatar-train-freq-4   # a control (CONTROLS)
    python benchmarks/minatar.py --cell Freeway-v1 rainbow-minatar-train-freq-1 --seeds 0 1   # a part: seeds 0, 1
    python benchmarks/minatar.py --next                        # the first missing cell, else the first stale one
    python benchmarks/minatar.py                               # the table and one PNG per game, from the JSON files

A cell that does not fit in a session is trained in parts: ``--seeds`` trains those of its 4
seeds alone (``jaxdqn train --first-seed``: each seed's key and envs are those it has in the whole
cell), into ``ROOT/NAME/GAME-seeds-A-B``, and writes ``results/minatar/parts/GAME-NAME-seeds-A-B.json``.
Once the parts hold every seed once, they are merged into the cell's JSON (``merge_parts``).

The cell process runs at low priority (``--nice``, default 19); pause it (SIGSTOP, e.g. with
``benchmarks/minatar_speed.py --pause-pid``) while timing anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

GAMES = ("Breakout-v1", "SpaceInvaders-v1", "Asterix-v1", "Freeway-v1", "Seaquest-v1")
PRESETS = ("minatar", "rainbow-minatar")
CELLS = tuple((game, preset) for game in GAMES for preset in PRESETS)  # each game's pair together
# Controls: a preset with flags, trained and stored as a cell is (``GAME-NAME.json``) to explain a
# cell's result; not among the 10 cells. ``minatar-train-freq-4``: the DQN making one update per
# 4 steps, as ``rainbow-minatar`` does (and "Revisiting Rainbow"'s DQN did), where ``minatar``
# makes one per step: with it, the pair also compares at one replay ratio. The other way to one
# ratio is ``rainbow-minatar-train-freq-1``: Rainbow making one update per step, as ``minatar``
# does (4x its updates; the target still synced every 250 updates, as the DQN control keeps 1000).
CONTROLS = {
    "minatar-train-freq-4": ("minatar", ("--loop.train-freq", "4")),
    "rainbow-minatar-train-freq-1": ("rainbow-minatar", ("--loop.train-freq", "1")),
}
RUNS = {preset: (preset, ()) for preset in PRESETS} | CONTROLS  # name -> (preset, flags)
# The report's counts of games where the second is at or above the first: the presets (the issue's
# comparison), then the pairs that make one update per step and one per 4 steps.
COMPARISONS = (
    PRESETS,
    ("minatar", "rainbow-minatar-train-freq-1"),
    ("minatar-train-freq-4", "rainbow-minatar"),
)
NUM_SEEDS, TOTAL_STEPS, EVAL_EVERY = 4, 1_000_000, 50_000
NOT_LEARNING = ("out", "checkpoint_every", "checkpoint_keep", "tensorboard")  # TrainConfig fields
RESULTS = Path(__file__).resolve().parent / "results" / "minatar"
PLOTS = Path(__file__).resolve().parent / "plots"
# The MinAtar paper's DQN (Young & Tian 2019: its network, 30 runs, the full set of 6 actions),
# read off the learning-curve figure of the MinAtar repository's README (img/learning_curves.gif,
# the paper's figure), at 1M and at 5M frames: a moving average of the last 100 training episodes'
# returns, acting epsilon-greedily at epsilon 0.1. Read by eye, to about one grid step's tenth.
PAPER_DQN = {
    "Breakout-v1": (9.5, 10.0),
    "SpaceInvaders-v1": (33.0, 43.0),
    "Asterix-v1": (9.0, 17.0),
    "Freeway-v1": (48.0, 50.0),
    "Seaquest-v1": (1.0, 20.0),
}


def cell_file(game: str, name: str) -> Path:
    return RESULTS / f"{game}-{name}.json"


def seeds_label(seeds: range) -> str:
    return f"seeds-{seeds[0]}-{seeds[-1]}"


def part_file(game: str, name: str, seeds: range) -> Path:
    return RESULTS / "parts" / f"{game}-{name}-{seeds_label(seeds)}.json"


def part_files(game: str, name: str) -> list[Path]:
    """The JSON files of the parts of ``name`` on ``game`` written so far."""
    return sorted((RESULTS / "parts").glob(f"{game}-{name}-seeds-*.json"))


def train_flags(game: str, name: str, seeds: range = range(NUM_SEEDS)) -> list[str]:
    """The ``jaxdqn train`` flags of a cell or control ``name`` on ``game``, less ``--out``; of its
    part of ``seeds`` (consecutive) where they are not all of them."""
    preset, flags = RUNS[name]
    block = ("--num-seeds", str(len(seeds))) + (("--first-seed", str(seeds[0])) if seeds[0] else ())
    return [
        *("--preset", preset, "--env-id", f"MinAtar/{game}", *block),
        *("--total-steps", str(TOTAL_STEPS), "--loop.eval-every", str(EVAL_EVERY), *flags),
    ]


def learning_settings(config: dict) -> dict:
    """A run's ``TrainConfig`` as a JSON dict (its ``config.json``), less the fields that only say
    where and how often it saves (``NOT_LEARNING``): what decides what the cell learns."""
    return {key: value for key, value in json.loads(json.dumps(config)).items() if key not in NOT_LEARNING}


def current_settings(game: str, name: str, seeds: range = range(NUM_SEEDS)) -> dict:
    """The settings a cell of ``name`` on ``game`` (its part of ``seeds``) trains with under this
    tree's code."""
    from jaxdqn.cli import parse_train_config

    return learning_settings(dataclasses.asdict(parse_train_config(train_flags(game, name, seeds))))


def changed_settings(recorded: dict, current: dict) -> list[str]:
    """The dotted names of the settings that differ between two ``learning_settings``, over the
    keys both have: a field added to the config since (with a default that keeps the old
    behaviour) is not a change."""
    from jaxdqn.config import config_differences

    return config_differences(recorded, current, shared_only=True)


def stale_because(game: str, name: str) -> list[str]:
    """Why the finished cell ``name`` on ``game`` no longer stands for this tree's code: the
    settings that changed since it was trained (``[]``: it stands; a cell without recorded
    settings is stale, as nothing says what trained it)."""
    cell = json.loads(cell_file(game, name).read_text())
    if "settings" not in cell:
        return ["(no settings recorded)"]
    return changed_settings(cell["settings"], current_settings(game, name))


def train_cell(game: str, name: str, out: Path, nice: int, seeds: range = range(NUM_SEEDS)) -> None:
    """Train the cell or control ``name`` (its part of ``seeds``) into ``out``, continuing a run
    that was stopped; low priority. A run folder trained with other settings is refused (it would
    stand for a cell it is not)."""
    from jaxdqn.host.runs import read_config

    if (out / "config.json").exists():
        changed = changed_settings(learning_settings(read_config(out)), current_settings(game, name, seeds))
        if changed:
            raise SystemExit(
                f"{out}: trained with other settings than {name} on {game} has now ({', '.join(changed)}); "
                "move it away or pick another --root"
            )
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()) and not (out / "summary.json").exists():
        command = ["jaxdqn", "train", "--resume", str(out)]
    elif not (out / "summary.json").exists():
        command = ["jaxdqn", "train", *train_flags(game, name, seeds), "--out", str(out)]
    else:
        return
    print("$", " ".join(command), flush=True)
    subprocess.run(command, check=True, preexec_fn=lambda: os.nice(nice))


def machine() -> dict:
    """The CPU (its model and LLVM's name for it, what XLA compiles for), cores and Python."""
    import llvmlite.binding  # numba's

    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    model = next(
        (line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), platform.processor()
    )
    return {
        "cpu": model,
        "llvm_cpu": llvmlite.binding.get_host_cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }


def commit() -> dict:
    """This tree's commit, with ``+changes`` where the working tree differs from it, and the
    installed jaxdqn's version (read before training: both name the code that trains)."""
    here = Path(__file__).resolve().parent
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--", "../jaxdqn"], cwd=here, capture_output=True, text=True
    )
    return {"commit": head + ("+changes" if dirty.stdout.strip() else ""), "jaxdqn": metadata.version("jaxdqn")}


def cell_result(game: str, name: str, out: Path, code: dict) -> dict:
    """The compact result of cell or control ``name`` from its finished run folder; ``code``: the
    commit and version that trained it (``commit()``)."""
    from jaxdqn.host.runs import load_curves, read_config

    summary = json.loads((out / "summary.json").read_text())
    steps, values = load_curves(out, "eval_return")
    config = read_config(out)
    every = config["loop"]["eval_every"]
    train_steps, train_values = load_curves(out, "episodic_return", bin_steps=every)
    preset, flags = RUNS[name]
    return {
        "game": game,
        "preset": preset,
        **({"control": name, "flags": list(flags)} if flags else {}),
        "num_seeds": summary["num_seeds"],
        "total_steps": summary["total_steps"],
        "final_eval_return": summary["final_eval_return"],
        "eval_curve": {"step": [int(s) for s in steps], "eval_return": np.round(values, 4).tolist()},
        # the training episodes' mean return per seed in each window between evaluations (the
        # policy as it trains, exploring): a noisy network's evaluation on its mean weights differs
        "train_curve": {"step": [int(s) for s in train_steps], "episodic_return": np.round(train_values, 3).tolist()},
        "settings": learning_settings(config),  # what trained it: a cell is stale once they change
        "wall_s": round(summary["wall_s"], 1),
        "sps": round(summary["sps"], 1),
        **code,
        "minatar": metadata.version("MinAtar"),
        "machine": machine(),
        "finished": datetime.date.today().isoformat(),
    }


def run_cell(game: str, name: str, root: Path, nice: int, seeds: range = range(NUM_SEEDS)) -> Path:
    """Train the cell (or its part of ``seeds``) and write its JSON; a part is merged into the
    cell's JSON once the parts hold every seed."""
    whole = seeds == range(NUM_SEEDS)
    out = root / name / (game if whole else f"{game}-{seeds_label(seeds)}")
    code = commit()  # before training: the code this process trains with
    train_cell(game, name, out, nice, seeds)
    path = cell_file(game, name) if whole else part_file(game, name, seeds)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cell_result(game, name, out, code), indent=1) + "\n")
    print(f"wrote {path}", flush=True)
    if not whole and (merged := merge_parts(game, name)) is not None:
        cell_file(game, name).write_text(json.dumps(merged, indent=1) + "\n")
        print(f"wrote {cell_file(game, name)}, merged from its parts", flush=True)
    return path


SEED_BLOCK = ("num_seeds", "first_seed")  # the settings in which a cell's parts differ from it


def merge_parts(game: str, name: str) -> dict | None:
    """The cell ``name`` on ``game`` made of its parts' JSON files, once they hold each of its
    seeds once (else ``None``): the seeds' results in seed order, the parts' wall time summed,
    the settings of the whole cell (``SEED_BLOCK`` aside, the parts' must agree) and each part's
    code and machine under ``parts``."""
    parts = [json.loads(path.read_text()) for path in part_files(game, name)]
    parts.sort(key=part_seeds)
    if [seed for part in parts for seed in part_seeds(part)] != list(range(NUM_SEEDS)):
        return None
    shared = [{k: v for k, v in part["settings"].items() if k not in SEED_BLOCK} for part in parts]
    changed = sorted({key for other in shared[1:] for key in changed_settings(shared[0], other)})
    if changed:
        raise SystemExit(
            f"the parts of {name} on {game} were trained with different settings ({', '.join(changed)}); "
            "rerun the odd one"
        )
    first = parts[0]

    def joined(curve: str, key: str) -> dict:
        steps = sorted(set.intersection(*(set(part[curve]["step"]) for part in parts)))
        rows = [row for part in parts for row in pick_steps(part[curve], key, steps)]
        return {"step": steps, key: rows}

    wall = sum(part["wall_s"] for part in parts)
    return {
        **{key: first[key] for key in ("game", "preset", "control", "flags", "total_steps") if key in first},
        "num_seeds": NUM_SEEDS,
        "final_eval_return": [value for part in parts for value in part["final_eval_return"]],
        "eval_curve": joined("eval_curve", "eval_return"),
        "train_curve": joined("train_curve", "episodic_return"),
        "settings": {**shared[0], "num_seeds": NUM_SEEDS, "first_seed": 0},
        "wall_s": round(wall, 1),
        "sps": round(NUM_SEEDS * first["total_steps"] / wall, 1),
        **{key: first[key] for key in ("commit", "jaxdqn", "minatar", "machine")},
        "finished": max(part["finished"] for part in parts),
        "parts": [
            {"seeds": part_seeds(part), "wall_s": part["wall_s"]}
            | {key: part[key] for key in ("sps", "commit", "machine", "finished")}
            for part in parts
        ],
    }


def part_seeds(part: dict) -> list[int]:
    """The seeds a part's JSON holds."""
    first = part["settings"].get("first_seed", 0)
    return list(range(first, first + part["num_seeds"]))


def parts_done() -> dict[tuple[str, str], list[int]]:
    """``(game, name) -> seeds`` of the parts of cells not yet merged."""
    done: dict[tuple[str, str], list[int]] = {}
    for game in GAMES:
        for name in RUNS:
            if cell_file(game, name).exists():
                continue
            for path in part_files(game, name):
                done.setdefault((game, name), []).extend(part_seeds(json.loads(path.read_text())))
    return done


def pick_steps(curve: dict, key: str, steps: list[int]) -> list[list[float]]:
    """A curve's rows (one per seed) at ``steps`` only."""
    columns = [curve["step"].index(step) for step in steps]
    return [[row[column] for column in columns] for row in curve[key]]


def late_mean(cell: dict, evaluations: int = 8) -> float:
    """The mean over seeds of a cell's last ``evaluations`` evaluations (the last 400k steps at one
    per 50k): a final figure less at the mercy of one evaluation's 10 episodes."""
    return float(np.mean(np.asarray(cell["eval_curve"]["eval_return"], float)[:, -evaluations:]))


def report(plots: bool = True) -> None:
    """The table of the finished cells and controls and (``plots``) one PNG per game with their
    evaluation curves."""
    from jaxdqn.host.metrics import bootstrap_ci, iqm
    from jaxdqn.host.plots import new_figure, plot_curve, save_figure

    print(
        "| game | preset | seeds x steps | final eval return (mean, 95% CI) | IQM | last 8 evals | paper's DQN at 1M "
        "/ 5M frames | wall (s) | SPS | commit |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    stale, current = {}, {}
    for game in GAMES:
        cells = {name: json.loads(cell_file(game, name).read_text()) for name in RUNS if cell_file(game, name).exists()}
        for name, cell in cells.items():
            final = np.asarray(cell["final_eval_return"])
            lo, hi = bootstrap_ci(final)
            changed = stale_because(game, name)
            stale[game, name] = changed
            print(
                f"| {game} | `{name}`{' (stale)' if changed else ''} | {cell['num_seeds']} x {cell['total_steps']:,} "
                f"| {final.mean():.2f} ({lo:.2f}-{hi:.2f}) | {iqm(final):.2f} | {late_mean(cell):.2f} | "
                f"{PAPER_DQN[game][0]:g} / {PAPER_DQN[game][1]:g} | {cell['wall_s']:.0f} | {cell['sps']:,.0f} | "
                f"`{cell['commit'][:7]}` |"
            )
        current |= {(game, name): cell for name, cell in cells.items() if not stale[game, name]}
        if cells and plots:
            fig = new_figure((6, 4))
            ax = fig.subplots()
            for name, cell in cells.items():
                curve = cell["eval_curve"]
                plot_curve(ax, np.asarray(curve["step"]), np.asarray(curve["eval_return"], float), name)
            ax.axhline(PAPER_DQN[game][1], color="gray", ls="--", lw=1, label="the paper's DQN at 5M frames")
            title = f"MinAtar {game}: {NUM_SEEDS} seeds, eval at epsilon 0.05 (mean, 95% CI)"
            ax.set(xlabel="env steps per seed", ylabel="eval return", title=title)
            ax.legend(loc="lower right")
            name = f"minatar_{game.split('-')[0].lower()}.png"
            print(f"  plot: {save_figure(fig, PLOTS / name, dpi=110)}")
    for first, second in COMPARISONS:
        pairs = [
            (current[game, first], current[game, second])
            for game in GAMES
            if {(game, first), (game, second)} <= current.keys()
        ]
        final = sum(np.mean(b["final_eval_return"]) >= np.mean(a["final_eval_return"]) for a, b in pairs)
        late = sum(late_mean(b) >= late_mean(a) for a, b in pairs)
        print(
            f"`{second}` at or above `{first}` (final mean): {final} of {len(pairs)} games with both cells current; "
            f"last 8 evals: {late} of {len(pairs)}"
        )
    missing = [f"{g} {p}" for g, p in CELLS if not cell_file(g, p).exists()]
    stale_cells = sum(bool(stale.get(cell)) for cell in CELLS)
    print(
        f"cells done: {len(CELLS) - len(missing)} of {len(CELLS)}, {stale_cells} of them stale; "
        f"missing: {', '.join(missing) or 'none'}"
    )
    for (game, name), seeds in parts_done().items():
        print(f"in parts: {game} {name}: seeds {', '.join(map(str, sorted(seeds)))} of 0 .. {NUM_SEEDS - 1} done")
    for (game, name), changed in stale.items():
        if changed:
            print(f"stale (to rerun: its settings changed since): {game} {name}: {', '.join(changed)}")


def main() -> None:
    here = Path(__file__).resolve().parent  # this file would shadow the minatar package
    sys.path[:] = [entry for entry in sys.path if Path(entry or ".").resolve() != here]
    parser = argparse.ArgumentParser()
    parser.add_argument("--cell", nargs=2, metavar=("GAME", "NAME"), help="run one cell (a preset) or control")
    parser.add_argument(
        "--next", action="store_true", help="run the first cell without a JSON file, else the first stale one"
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", metavar="SEED", help="with --cell: train only these consecutive seeds (a part)"
    )
    parser.add_argument("--root", type=Path, default=Path("runs/minatar"), help="the cells' run folders")
    parser.add_argument("--nice", type=int, default=19, help="the cell process's niceness")
    args = parser.parse_args()
    if args.seeds and not args.cell:
        parser.error("--seeds needs --cell GAME NAME: the seeds of which cell")
    if args.cell:
        game, name = args.cell
        if game not in GAMES or name not in RUNS:
            parser.error(f"--cell {game} {name}: not a cell or control; games {GAMES}, names {tuple(RUNS)}")
        seeds = range(NUM_SEEDS)
        if args.seeds:
            seeds = range(args.seeds[0], args.seeds[-1] + 1)
            if list(seeds) != args.seeds or not set(seeds) <= set(range(NUM_SEEDS)):
                given = " ".join(map(str, args.seeds))
                parser.error(f"--seeds {given}: give consecutive seeds of 0 .. {NUM_SEEDS - 1}, e.g. --seeds 0 1")
        run_cell(game, name, args.root, args.nice, seeds)
    elif args.next:
        todo = [cell for cell in CELLS if not cell_file(*cell).exists()]
        todo = todo or [cell for cell in CELLS if stale_because(*cell)]
        if not todo:
            print("every cell is done and current")
            return
        run_cell(*todo[0], args.root, args.nice)
    report()


if __name__ == "__main__":
    main()
