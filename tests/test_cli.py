"""The command line's own surface: what ``--help`` lists and how it reads, ``--version``, and the
flags that are read before tyro's (``--preset``, ``--report``, the multi-host flags)."""

import contextlib
import dataclasses
import importlib.metadata
import io
import re

import pytest

from jaxdqn import cli

BOX_LINE = re.compile(r"^│(.*)│$")
FLAG_LINE = re.compile(r"^ *-")


def help_of(args: list[str], monkeypatch, columns: int = 100) -> str:
    """``jaxdqn ARGS --help`` as it prints at ``columns`` columns to a UTF-8 terminal (tyro draws
    its boxes for an encoding spelled ``utf-8``, which pytest's capture is not)."""
    monkeypatch.setenv("COLUMNS", str(columns))
    printed = io.TextIOWrapper(io.BytesIO(), encoding="utf-8")
    with contextlib.redirect_stdout(printed):
        assert cli.main([*args, "--help"]) == 0
    printed.seek(0)
    return printed.read()


def flag_lines(text: str) -> list[str]:
    """The lines of a help that start with a flag (inside tyro's boxes or not), box edges removed."""
    lines = [line.strip("│ ") for line in text.splitlines()]
    return [line for line in lines if line.startswith("-")]


def premature_breaks(text: str) -> list[tuple[str, str]]:
    """Pairs of consecutive help lines inside a tyro box where the second's first word would have
    fit on the first: the wrapper fills each line, so such a break was in the help text itself."""
    found = []
    rows = [match.group(1) for line in text.splitlines() if (match := BOX_LINE.match(line))]
    for first, second in zip(rows, rows[1:]):
        if FLAG_LINE.match(first) or FLAG_LINE.match(second) or not first.strip() or not second.strip():
            continue
        if set(first.strip()) == {"─"} or set(second.strip()) == {"─"}:
            continue
        indent = len(second) - len(second.lstrip())
        if indent != len(first) - len(first.lstrip()):
            continue
        word = second.split()[0]
        if len(first.rstrip()) + 1 + len(word) <= len(first) - 1:  # the text may run to one space before │
            found.append((first.strip(), second.strip()))
    return found


def test_the_premature_break_check_sees_a_hard_line_break():
    box = "╭─ x ──────────────────────────────╮\n│ --flag INT                       │\n"
    fitted = box + "│       a help that wraps at the   │\n│       width of the box.          │\n"
    assert premature_breaks(fitted) == []
    broken = box + "│       a help that breaks         │\n│       early.                     │\n"
    assert premature_breaks(broken) == [("a help that breaks", "early.")]


@pytest.mark.parametrize("command", [["train"], ["tabular"]])
@pytest.mark.parametrize("columns", [80, 100])  # wider, tyro sets its boxes side by side
def test_no_help_text_breaks_in_mid_sentence(command, columns, monkeypatch):
    """A field docstring's line breaks do not reach ``--help`` (``cli.reflow_field_help``)."""
    text = help_of(command, monkeypatch, columns)
    assert "│" in text  # tyro's boxes: the check reads them
    assert premature_breaks(text) == []


def test_a_field_help_is_its_docstring_on_one_line():
    docstrings = cli.field_docstrings(cli.TrainConfig)
    assert docstrings["out"] == (
        "Output folder for config.json, metrics.jsonl, summary.json and checkpoints/ (None: write nothing)."
    )
    assert all("\n" not in text and "  " not in text for text in docstrings.values())
    cli.reflow_config_help()
    (out,) = [field for field in dataclasses.fields(cli.TrainConfig) if field.name == "out"]
    assert out.metadata["help"] == docstrings["out"]


def test_train_help_lists_the_preset_and_the_multi_host_flags(monkeypatch):
    lines = flag_lines(help_of(["train"], monkeypatch))
    for flag in ("--preset NAME", "--coordinator HOST:PORT", "--num-processes N", "--process-id I"):
        assert flag in lines, flag
    assert "--replay.n-step INT" in lines and "--loop.host-acting, --loop.no-host-acting" in lines


@pytest.mark.parametrize("command", [["sweep"], ["train", "--resume", "DIR"]])
def test_sweep_and_resume_help_list_the_multi_host_flags(command, monkeypatch):
    lines = [line.split("  ")[0] for line in flag_lines(help_of(command, monkeypatch))]
    assert {"--coordinator HOST:PORT", "--num-processes N", "--process-id I"} <= set(lines)


def test_tabular_help_lists_preset_and_report_as_flags(monkeypatch):
    lines = [line.split("  ")[0] for line in flag_lines(help_of(["tabular"], monkeypatch))]
    assert "--preset NAME" in lines and "--report, --no-report" in lines


def test_the_help_says_over_what_beta_anneals(monkeypatch):
    text = " ".join(help_of(["train"], monkeypatch).replace("│", " ").split())
    assert "annealed linearly to 1 over the schedule horizon (``schedule_steps``, or ``total_steps``" in text


def test_the_flags_read_before_tyro_still_parse():
    _, (cfg, report) = cli.parse_command(["tabular", "--preset", "taxi", "--report", "--num-seeds", "2"])
    assert report and cfg.env_id == "Taxi-v4" and cfg.num_seeds == 2
    assert cli.parse_command(["tabular", "--preset", "taxi"])[1][1] is False
    argv = ["train", "--preset", "cartpole", "--coordinator", "h0:1234", "--num-processes", "2", "--process-id", "1"]
    _, cfg = cli.parse_command(argv)
    assert cfg.num_seeds == 8 and cfg.loop.train_freq == 10
    with pytest.raises(ValueError, match="split_process_flags"):  # tyro sees them only if nothing took them
        cli.parse_train_config(["--coordinator", "h0:1234", "--num-processes", "2", "--process-id", "1"])
    with pytest.raises(ValueError, match="preset='cartpol' is unknown"):
        cli.parse_command(["train", "--preset", "cartpol"])


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"jaxdqn {importlib.metadata.version('jaxdqn')}\n"
    assert cli.version() == "jaxdqn 0.3.0"  # pyproject.toml's version, as installed
