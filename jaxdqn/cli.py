"""``jaxdqn`` command line.

- ``jaxdqn train [--preset NAME] [--FIELD VALUE ...]``: tyro over ``TrainConfig``: top-level
  flags (``--env-id``, ``--num-seeds``, ``--total-steps``, ``--seed``, ``--out``,
  ``--checkpoint-every``, ``--tensorboard``, ...) and one flag per field of each section
  (``--agent.double``, ``--replay.n-step``, ``--loop.train-freq``, ...). ``--preset NAME`` picks
  the defaults that the other flags then override.
- ``jaxdqn train --resume DIR [--total-steps N]``: continue a saved run (or sweep).
- ``jaxdqn sweep [train flags] --grid lr=1e-4,1e-3 gamma=0.98,0.99 [--random N]``: every
  setting x ``--num-seeds`` seeds in one process (``jaxdqn.host.sweeps``).
- ``jaxdqn tabular [--preset NAME] [--report] [--FIELD VALUE ...]``: tyro over ``TabularConfig``
  (``jaxdqn.host.tabular``).
- ``jaxdqn eval DIR [--episodes N] [--epsilon E] [--checkpoint STEP] [--video PATH]``.
- ``jaxdqn plot DIR [DIR ...] --out FILE.png [--iqm]``.
- ``jaxdqn compare DIR [DIR ...] [--metric final|auc] [--json] [--plot FILE.png] [--reps N]
  [--seed N]``: IQM, bootstrap intervals and the probability of improvement over seeds
  (``jaxdqn.host.compare``).
- ``jaxdqn doctor DIR [--json]``: the run's red flags (``jaxdqn.host.doctor``); exit status 0
  when there is none, 1 when there is one or more.
- ``train`` and ``sweep`` also take ``--coordinator HOST:PORT --num-processes N --process-id I``:
  one process of a multi-host run (``jaxdqn.host.distributed``).
- ``jaxdqn --version``.

The help of the config flags is the fields' docstrings (tyro), each paragraph reflowed to one
line first (``reflow_field_help``), so that ``--help`` wraps it to the terminal.

Every command splits the CPU into two JAX devices (``use_two_cpu_devices``) and keeps compiled
XLA programs on disk (``use_compilation_cache``): a run starts by compiling seconds of
programs, which a repeated configuration then reads back instead.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import importlib.metadata
import inspect
import json
import os
import re
import sys
import textwrap
import types
from pathlib import Path
from typing import Annotated

import jax
import tyro

from jaxdqn.config import SECTIONS, TabularConfig, TrainConfig
from jaxdqn.host.faults import NonFiniteError, RunFault
from jaxdqn.presets import PRESETS, TABULAR_PRESETS, get_preset, get_tabular_preset

USAGE = """usage: jaxdqn COMMAND [--help] [flags]
       jaxdqn --version

commands:
  train   train DQN on S seeds in one process (jaxdqn train --resume DIR continues a saved run)
  sweep   train a grid (or random draws) of hyperparameter settings x S seeds in one process
  tabular tabular Q-learning and its family on envs with Discrete observations, S seeds in one process
  eval    evaluate every seed of a saved run (a checkpoint, or a tabular run's tables)
  plot    learning curves of one or more runs as a PNG
  compare compare runs (and sweep settings) over seeds: IQM, 95% bootstrap CIs, probability of improvement
  doctor  the red flags of a run (the DQN debugging checklist): exit 0 when there is none, 1 otherwise"""


def fail(command: str, error: Exception) -> int:
    print(f"jaxdqn {command}: error: {error}", file=sys.stderr)
    return 2


def one_line_paragraphs(text: str) -> str:
    """``text`` (a docstring) dedented, with each paragraph's line breaks and runs of spaces
    made single spaces; paragraphs stay apart."""
    paragraphs = re.split(r"\n\s*\n", inspect.cleandoc(text))
    return "\n\n".join(" ".join(paragraph.split()) for paragraph in paragraphs)


def field_docstrings(cls: type) -> dict[str, str]:
    """The docstrings of the dataclass ``cls``'s fields (the string under each field, as tyro and
    the API reference read them), each paragraph on one line; ``{}`` without the source."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]  # a ClassDef
    found = {}
    for node, after in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            found[node.target.id] = one_line_paragraphs(after.value.value)
    return found


def reflow_field_help(cls: type) -> None:
    """Hand tyro the docstring of each field of ``cls`` reflowed (``field_docstrings``), as the
    ``dataclasses.field(metadata={"help": ...})`` that tyro reads before a docstring. tyro keeps
    the line break before every indented continuation line of a field docstring, which ``--help``
    then shows in mid-sentence; a help set otherwise is left as it is."""
    docstrings = field_docstrings(cls)
    for field in dataclasses.fields(cls):
        if field.name in docstrings and "help" not in field.metadata:
            field.metadata = types.MappingProxyType({**field.metadata, "help": docstrings[field.name]})


@functools.cache
def reflow_config_help() -> None:
    """``reflow_field_help`` on every dataclass whose fields are flags, once per process."""
    for cls in (TrainConfig, *SECTIONS.values(), TabularConfig):
        reflow_field_help(cls)


PROCESS_FLAGS_HELP = {
    "coordinator": "HOST:PORT of process 0, which every process of a multi-host run joins "
    "(jaxdqn.host.distributed; give all three multi-host flags or none)",
    "num_processes": "the processes of the multi-host run, one per host",
    "process_id": "this process's index in the multi-host run, 0 .. N-1",
}


def process_flags_parser() -> argparse.ArgumentParser:
    """The multi-host flags (``split_process_flags``), also a parent of the argparse parsers
    whose ``--help`` lists them."""
    parser = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    group = parser.add_argument_group("multi-host flags (one process of a run over several hosts)")
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT", help=PROCESS_FLAGS_HELP["coordinator"])
    group.add_argument("--num-processes", type=int, default=None, metavar="N", help=PROCESS_FLAGS_HELP["num_processes"])
    group.add_argument("--process-id", type=int, default=None, metavar="I", help=PROCESS_FLAGS_HELP["process_id"])
    return parser


def sentence(text: str) -> str:
    """``text`` capitalised, with a full stop: an argparse help as tyro's helps read."""
    return f"{text[0].upper()}{text[1:]}."


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProcessFlags:
    """The multi-host flags as fields, for ``TrainFlags``."""

    coordinator: Annotated[
        str | None, tyro.conf.arg(metavar="HOST:PORT", help=sentence(PROCESS_FLAGS_HELP["coordinator"]))
    ] = None
    num_processes: Annotated[
        int | None, tyro.conf.arg(metavar="N", help=sentence(PROCESS_FLAGS_HELP["num_processes"]))
    ] = None
    process_id: Annotated[int | None, tyro.conf.arg(metavar="I", help=sentence(PROCESS_FLAGS_HELP["process_id"]))] = (
        None
    )


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainFlags:
    """What ``jaxdqn train`` parses: the preset, ``TrainConfig``'s flags and the multi-host flags
    (these two without a prefix). The preset and the multi-host flags are read before (the
    preset picks the defaults; ``split_process_flags``): they are fields so that ``--help`` lists
    them."""

    preset: Annotated[
        str | None,
        tyro.conf.arg(
            metavar="NAME",
            help=f"Start from this preset's settings, which the other flags override: one of {', '.join(PRESETS)}.",
        ),
    ] = None
    config: Annotated[TrainConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=TrainConfig)
    processes: Annotated[ProcessFlags, tyro.conf.arg(name="")] = dataclasses.field(default_factory=ProcessFlags)


def parse_with_preset(argv: list[str], flags_class, preset_of, config_class, prog: str, description: str):
    """``flags_class`` (``TrainFlags``, ``TabularFlags``) parsed from ``argv`` by tyro, its
    ``config`` defaulting to the settings of ``--preset NAME`` (``preset_of(NAME)``, read first)
    or to ``config_class()``."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    known, _ = pre.parse_known_args(argv)
    default = preset_of(known.preset) if known.preset else config_class()
    reflow_config_help()
    default_flags = flags_class(preset=known.preset, config=default)
    return tyro.cli(flags_class, default=default_flags, args=argv, prog=prog, description=description)


def parse_train_config(argv: list[str]) -> TrainConfig:
    """``TrainConfig`` from train flags; ``--preset`` supplies the defaults. The multi-host
    flags are for ``split_process_flags`` to take out first: ``ValueError`` when they are left."""
    description = "Train DQN-family agents on many seeds in one process (--resume DIR: continue a saved run)."
    flags = parse_with_preset(argv, TrainFlags, get_preset, TrainConfig, "jaxdqn train", description)
    if flags.processes != ProcessFlags():
        raise ValueError("the multi-host flags are read by jaxdqn.cli.split_process_flags (as main does), first")
    return flags.config


def parse_resume(argv: list[str]) -> argparse.Namespace | None:
    """``--resume DIR [--total-steps N]``, or ``None`` when ``--resume`` is absent; any other
    flag is an error (a resumed run keeps its saved config)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--resume", default=None)
    known, _ = pre.parse_known_args(argv)
    if known.resume is None:
        return None
    resume = argparse.ArgumentParser(
        prog="jaxdqn train",
        description="Continue a saved run (or sweep) from its latest checkpoint, with its saved config.",
        exit_on_error=False,
        parents=[process_flags_parser()],
    )
    resume.add_argument("--resume", required=True, metavar="DIR", help="the run folder (jaxdqn train --out DIR)")
    resume.add_argument(
        "--total-steps",
        type=int,
        default=None,
        metavar="N",
        help="go on to N env steps per seed (default: the saved run's)",
    )
    args, unknown = resume.parse_known_args(argv)
    if unknown:
        raise ValueError(
            f"--resume continues a run with its saved config; only --total-steps may be added (got {' '.join(unknown)})"
        )
    return args


def parse_train(argv: list[str]) -> TrainConfig | argparse.Namespace:
    """A ``TrainConfig``, or the ``--resume`` arguments when ``--resume`` is given."""
    resumed = parse_resume(argv)
    return parse_train_config(argv) if resumed is None else resumed


def train_command(argv: list[str]) -> int:
    from jaxdqn.host.training import resume, train

    try:
        parsed = parse_train(argv)
        if isinstance(parsed, argparse.Namespace):
            result = resume(parsed.resume, total_steps=parsed.total_steps)
        else:
            result = train(parsed)
    except SystemExit as exit_:  # tyro has printed the help, or the flag error with its message
        return int(exit_.code or 0)
    except (ValueError, TypeError, argparse.ArgumentError) as error:
        return fail("train", error)
    summary = result.summary
    stats = summary["final_eval_return_stats"]
    print(json.dumps({k: summary[k] for k in ("env_id", "num_seeds", "total_steps", "wall_s", "sps")}))
    print(
        f"final eval return over {summary['num_seeds']} seeds: {stats['mean']:.2f} +- {stats['std']:.2f} "
        f"(IQM {stats['iqm']:.2f}); wall {summary['wall_s']:.1f}s; {summary['sps']:,.0f} SPS"
    )
    return 0


def parse_sweep(argv: list[str]):
    """``(TrainConfig, settings)`` from sweep flags: ``--grid SPEC ...`` and ``--random N`` are the
    sweep's own, everything else is a ``jaxdqn train`` flag."""
    from jaxdqn.host.sweeps import grid, random_settings

    pre = argparse.ArgumentParser(
        prog="jaxdqn sweep",
        usage="jaxdqn sweep [train flags] (--grid NAME=V1,V2 ... | --random N --grid NAME=LO:HI[:log] ...)",
        description="Every setting x --num-seeds seeds in one process. Every jaxdqn train flag sets what the "
        "settings share (jaxdqn train --help lists them); NAME is a sweepable hyperparameter (lr, gamma, tau, "
        "start_e, ...), its field name or its config path (optim.learning_rate), or learner.NAME for a value "
        "the learner declares.",
        add_help=False,
        exit_on_error=False,
        parents=[process_flags_parser()],
    )
    pre.add_argument(
        "--grid",
        nargs="+",
        default=None,
        metavar="NAME=VALUES",
        help="values per hyperparameter: "
        "V1,V2,... for a grid (every combination), LO:HI or LO:HI:log for a range with --random",
    )
    pre.add_argument("--random", type=int, default=None, metavar="N", help="N random draws from the --grid ranges")
    known, rest = pre.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        pre.print_help()
        raise SystemExit(0)
    cfg = parse_train_config(rest)
    if not known.grid:
        raise ValueError("jaxdqn sweep needs --grid NAME=VALUES ... (e.g. --grid lr=1e-4,1e-3 gamma=0.98,0.99)")
    settings = grid(known.grid) if known.random is None else random_settings(known.grid, known.random, cfg.seed)
    return cfg, settings


def sweep_command(argv: list[str]) -> int:
    from jaxdqn.host.sweeps import setting_label
    from jaxdqn.host.training import sweep

    try:
        cfg, settings = parse_sweep(argv)
        result = sweep(cfg, settings)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    except (ValueError, TypeError, argparse.ArgumentError) as error:
        return fail("sweep", error)
    summary = result.summary
    print(json.dumps({k: summary[k] for k in ("env_id", "num_seeds", "total_steps", "wall_s", "sps")}))
    print(f"final eval return over {cfg.num_seeds} seeds, per setting:")
    for row in summary["settings"]:
        print(f"  {setting_label(row['params'])}: {row['mean']:.2f} +- {row['std']:.2f} (IQM {row['iqm']:.2f})")
    return 0


def parse_eval(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="jaxdqn eval", description="Evaluate every seed of a saved run from one of its checkpoints."
    )
    parser.add_argument("run_dir", help="a run folder written by jaxdqn train --out")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per seed (default 10)")
    parser.add_argument("--epsilon", type=float, default=0.0, help="epsilon-greedy evaluation (default 0: greedy)")
    parser.add_argument("--checkpoint", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--video", default=None, help="also record one episode of seed 0 as this .mp4 file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the evaluation envs (default 0)")
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    return parser.parse_args(argv)


def eval_command(argv: list[str]) -> int:
    from jaxdqn.host.evaluation import evaluate_run
    from jaxdqn.host.sweeps import setting_label

    args = parse_eval(argv)
    try:
        result = evaluate_run(
            args.run_dir,
            episodes=args.episodes,
            epsilon=args.epsilon,
            checkpoint=args.checkpoint,
            video=args.video,
            seed=args.seed,
        )
    except (ValueError, TypeError) as error:
        return fail("eval", error)
    print(f"{result['env_id']} at step {result['step']}, {args.episodes} episodes per seed, epsilon {args.epsilon}:")
    for s, row in enumerate(result["per_seed"]):
        print(f"  seed {s}: {row['mean']:.2f} +- {row['std']:.2f}")
    for row in result.get("settings", []):
        print(f"  setting {setting_label(row['params'])}: {row['mean']:.2f} +- {row['std']:.2f} over its seeds")
    over = result["over_seeds"]
    ci = f", 95% CI [{over['ci95'][0]:.2f}, {over['ci95'][1]:.2f}]" if over["ci95"] else ""
    print(f"over {len(result['per_seed'])} seeds: {over['mean']:.2f} +- {over['std']:.2f} (IQM {over['iqm']:.2f}{ci})")
    if "video" in result:
        print(f"video of seed 0: {result['video']}")
    if args.json:
        try:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(result, indent=2))
        except OSError as error:
            return fail("eval", error)
    return 0


@dataclasses.dataclass(frozen=True, kw_only=True)
class TabularFlags:
    """What ``jaxdqn tabular`` parses: the preset (read before, to pick the defaults), the
    report switch and ``TabularConfig``'s flags (without a prefix)."""

    preset: Annotated[
        str | None,
        tyro.conf.arg(
            metavar="NAME",
            help="Start from this preset's settings, which the other flags override: one of "
            f"{', '.join(TABULAR_PRESETS)}.",
        ),
    ] = None
    report: bool = False
    """Also report how far each seed's table is from Q* (value iteration of the env's model)."""
    config: Annotated[TabularConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=TabularConfig)


def parse_tabular(argv: list[str]) -> tuple[TabularConfig, bool]:
    """``(TabularConfig, report)`` from tabular flags; ``--preset`` supplies the defaults."""
    description = "Tabular Q-learning, SARSA, Expected SARSA or Double Q-learning, many seeds in one process."
    flags = parse_with_preset(argv, TabularFlags, get_tabular_preset, TabularConfig, "jaxdqn tabular", description)
    return flags.config, flags.report


def tabular_command(argv: list[str]) -> int:
    from jaxdqn.host.tabular import train_tabular

    try:
        cfg, report = parse_tabular(argv)
        result = train_tabular(cfg, report=report)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    except (ValueError, TypeError) as error:
        return fail("tabular", error)
    summary, stats = result.summary, result.summary["final_eval_return_stats"]
    print(json.dumps({k: summary[k] for k in ("env_id", "algo", "num_seeds", "total_steps", "wall_s", "sps")}))
    print(
        f"final greedy return over {summary['num_seeds']} seeds: {stats['mean']:.3f} +- {stats['std']:.3f} "
        f"(IQM {stats['iqm']:.3f}); wall {summary['wall_s']:.1f}s; {summary['sps']:,.0f} SPS"
    )
    if "q_error" in summary:
        names = {
            "all_states": "max |Q - Q*| per seed, all states",
            "visited_states": "max |Q - Q*| per seed, states the greedy policy visits",
            "visited_greedy": "max |Q - Q*| per seed, the greedy actions there",
            "optimal_share": "share of those states whose greedy action is optimal",
        }
        for key, name in names.items():
            print(f"{name}: {', '.join(f'{e:.3g}' for e in summary['q_error'][key])}")
    return 0


def parse_plot(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="jaxdqn plot", description="Learning curves (eval and training returns) of one or more runs."
    )
    parser.add_argument("run_dirs", nargs="+", help="run folders written by jaxdqn train --out")
    parser.add_argument("--out", required=True, help="the PNG file to write")
    parser.add_argument("--iqm", action="store_true", help="interquartile mean over seeds instead of the mean")
    parser.add_argument("--labels", nargs="+", default=None, help="legend labels, one per run (default: folder names)")
    return parser.parse_args(argv)


def plot_command(argv: list[str]) -> int:
    from jaxdqn.host.plots import plot_runs

    args = parse_plot(argv)
    try:
        path = plot_runs(args.run_dirs, args.out, use_iqm=args.iqm, labels=args.labels)
    except (ValueError, TypeError) as error:
        return fail("plot", error)
    print(f"wrote {path}")
    return 0


def parse_compare(argv: list[str]) -> argparse.Namespace:
    from jaxdqn.host.compare import DEFAULT_REPS, METRICS

    parser = argparse.ArgumentParser(
        prog="jaxdqn compare",
        description="Compare runs over their seeds, each run folder an entry and each setting of a sweep's folder "
        "too: per entry the seeds, the mean and the IQM of one score per seed with its 95% stratified bootstrap "
        "interval, and from the second entry on the probability that it improves on the first, P(X > Y) over "
        "seed pairs (ties 1/2), with its 95% interval (Agarwal et al. 2021; rliable's definitions). Entries must "
        "share the env and the evaluation steps.",
    )
    parser.add_argument(
        "run_dirs",
        nargs="+",
        metavar="RUN_OR_SWEEP",
        help="run folders (jaxdqn train --out, jaxdqn sweep --out); A+B is one entry of runs A and B, parts of one "
        "run's seeds (jaxdqn train --first-seed)",
    )
    parser.add_argument(
        "--metric",
        choices=METRICS,
        default="final",
        help="the score per seed: final, its last eval return (summary.json's final_eval_return); auc, the area "
        "under its eval curve per env step, trapezoids from its first evaluation to its last divided by the steps "
        "between them, a mean return over the run that is higher for learning sooner (default final)",
    )
    parser.add_argument(
        "--reps",
        type=int,
        default=DEFAULT_REPS,
        metavar="N",
        help=f"bootstrap resamples per interval (default {DEFAULT_REPS}, as summary.json's intervals)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the bootstrap draws (default 0): the same seed, the same output",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument(
        "--plot",
        default=None,
        metavar="FILE.png",
        help="also draw the eval curves and the IQM intervals side by side into this PNG (the plot extra)",
    )
    return parser.parse_args(argv)


def compare_command(argv: list[str]) -> int:
    from jaxdqn.host.compare import compare, report

    args = parse_compare(argv)
    try:
        result = compare(args.run_dirs, metric=args.metric, reps=args.reps, seed=args.seed, plot=args.plot)
    except (ValueError, TypeError) as error:
        return fail("compare", error)
    print(json.dumps(result, indent=2) if args.json else report(result))
    return 0


def parse_doctor(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="jaxdqn doctor",
        description="The red flags of a finished or running run, in the DQN debugging checklist's order, with the "
        "evidence per seed and what to try. Exit status: 0 no red flag, 1 one or more, 2 an error.",
    )
    parser.add_argument("run_dir", help="a run folder written by jaxdqn train --out")
    parser.add_argument("--json", action="store_true", help="print the red-flag rows as JSON instead")
    return parser.parse_args(argv)


def doctor_command(argv: list[str]) -> int:
    from jaxdqn.host.doctor import diagnose, report

    args = parse_doctor(argv)
    try:
        diagnosis = diagnose(args.run_dir)
    except (ValueError, TypeError, OSError) as error:
        return fail("doctor", error)
    print(json.dumps(diagnosis.flags, indent=2) if args.json else report(diagnosis))
    return 1 if diagnosis.flags else 0


PARSERS = {
    "train": parse_train,
    "sweep": parse_sweep,
    "tabular": parse_tabular,
    "eval": parse_eval,
    "plot": parse_plot,
    "compare": parse_compare,
    "doctor": parse_doctor,
}


def parse_command(argv: list[str]):
    """What ``jaxdqn ARGV`` would run, parsed and validated but not run: ``(command, parsed)``.
    Raises what the command would report (``ValueError``, or ``SystemExit`` for a flag error), so
    a documented command line can be checked without training (``tests/test_docs.py``)."""
    if not argv or argv[0] not in PARSERS:
        raise ValueError(f"unknown command {argv[:1]}; available: {', '.join(PARSERS)}")
    command, rest = argv[0], list(argv[1:])
    if command in ("train", "sweep"):
        _, rest = split_process_flags(rest)
    return command, PARSERS[command](rest)


COMMANDS = {
    "train": train_command,
    "sweep": sweep_command,
    "tabular": tabular_command,
    "eval": eval_command,
    "plot": plot_command,
    "compare": compare_command,
    "doctor": doctor_command,
}


def use_two_cpu_devices() -> None:
    """Split the host CPU into two JAX devices (actor and learner; see ``jaxdqn.core``) unless
    JAX is already initialised or the user chose a device count with XLA_FLAGS."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    try:
        jax.config.update("jax_num_cpu_devices", 2)
    except RuntimeError:  # the backend is already up (e.g. main() called from a program)
        pass


# Every program is cached: reading one from disk beats compiling it even for the small
# programs of a CartPole run (measured in commit f4565bb).
CACHE_MIN_COMPILE_SECONDS = 0.0
# Past this size JAX deletes the least recently read programs (a CartPole run stores ~0.4 MB
# in ~50 programs).
CACHE_MAX_BYTES = 2**30


def use_compilation_cache() -> None:
    """Keep the compiled XLA programs on disk, so that a run whose programs were compiled
    before (the same network, batch, seeds and envs) starts without compiling them.
    The folder is ``JAXDQN_COMPILATION_CACHE`` (default
    ``$XDG_CACHE_HOME/jaxdqn/xla``, i.e. ``~/.cache/jaxdqn/xla``); ``JAXDQN_COMPILATION_CACHE=off``
    turns the cache off. It holds at most ``CACHE_MAX_BYTES``, the least recently used programs
    going first. A cache folder set for JAX itself (``JAX_COMPILATION_CACHE_DIR``) is left as
    it is."""
    if jax.config.jax_compilation_cache_dir:  # type: ignore[attr-defined]  # an untyped JAX flag
        return
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.environ.get("JAXDQN_COMPILATION_CACHE", os.path.join(base, "jaxdqn", "xla"))
    if path.lower() == "off":
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_SECONDS)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)


def split_process_flags(argv: list[str]) -> tuple[argparse.Namespace | None, list[str]]:
    """``--coordinator HOST:PORT --num-processes N --process-id I`` (one process of a multi-host
    run, ``jaxdqn.host.distributed``), or ``None`` when absent; and the rest of ``argv``."""
    known, rest = process_flags_parser().parse_known_args(argv)
    given = [known.coordinator is not None, known.num_processes is not None, known.process_id is not None]
    if any(given) and not all(given):
        raise ValueError("a multi-host run needs all of --coordinator HOST:PORT --num-processes N --process-id I")
    return (known if all(given) else None), rest


def join_processes(argv: list[str]) -> list[str]:
    """Strip the multi-host flags (``split_process_flags``) from ``argv`` and join the other
    processes; the rest of ``argv``."""
    known, rest = split_process_flags(argv)
    if known is not None:
        from jaxdqn.host import distributed

        distributed.initialize(known.coordinator, known.num_processes, known.process_id)
    return rest


def version() -> str:
    """``jaxdqn --version``'s line: the installed distribution's version."""
    return f"jaxdqn {importlib.metadata.version('jaxdqn')}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--version"]:
        print(version())
        return 0
    use_two_cpu_devices()
    use_compilation_cache()
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        return fail(command, ValueError(f"unknown command {command!r}; available: {', '.join(COMMANDS)}"))
    try:
        if command in ("train", "sweep"):
            rest = join_processes(rest)
        return COMMANDS[command](rest)
    except (ValueError, TypeError, argparse.ArgumentError, RunFault, NonFiniteError) as error:
        return fail(command, error)  # a fault (a full disk, a damaged checkpoint) or NaN names itself
    except SystemExit as exit_:  # argparse has printed the help, or a flag error with its message
        return int(exit_.code or 0)


if __name__ == "__main__":
    sys.exit(main())
