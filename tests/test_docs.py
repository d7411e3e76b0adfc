"""The README's and the docs' commands parse: every ``jaxdqn`` command line in a ``bash`` block is
parsed and validated by the command line itself (``jaxdqn.cli.parse_command``, nothing trained),
and so is every inline code span of the text that is a whole command line (``jaxdqn ...``) or
config flags with their values (``--loop.train-freq 4``); every config flag an inline span names
is one of ``jaxdqn train --help``; every ``pip install`` names extras the project declares, every
``python benchmarks/X.py`` exists, and every ``python`` block compiles. The site's link rules
(``docs/hooks.py``) are checked here too, and that ``docs/cli.md`` holds the command line's help
as it prints now; ``mkdocs build --strict`` itself runs in ``.ci/run``."""

from __future__ import annotations

import functools
import importlib.metadata
import importlib.util
import re
import shlex
from pathlib import Path

import pytest

from jaxdqn import cli

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "benchmarks").glob("*.md")), *sorted((ROOT / "docs").rglob("*.md"))]
BLOCK = re.compile(r"^( *)```(\w+)\n(.*?)^\1```", re.S | re.M)
SEPARATORS = {"&&", "||", ";", "|"}


def blocks(page: Path, language: str) -> list[str]:
    """The page's fenced blocks of one language, dedented."""
    found = []
    for indent, lang, body in BLOCK.findall(page.read_text()):
        if lang == language:
            found.append("\n".join(line[len(indent) :] for line in body.splitlines()))
    return found


def commands(script: str) -> list[list[str]]:
    """Simple commands of a shell snippet: continuation lines joined, comments dropped, split at
    ``&&``, ``;`` and pipes, leading ``NAME=value`` assignments removed."""
    found: list[list[str]] = []
    for line in script.replace("\\\n", " ").splitlines():
        current: list[str] = []
        for token in [*shlex.split(line, comments=True), ";"]:
            if token in SEPARATORS:
                while current and re.fullmatch(r"[A-Z_]+=.*", current[0]):
                    current.pop(0)
                if current:
                    found.append(current)
                current = []
            else:
                current.append(token)
    return found


def documented(program: str) -> list[tuple[str, list[str]]]:
    """``(page, argv)`` of every documented command line that starts with ``program``."""
    return [
        (page.relative_to(ROOT).as_posix(), argv)
        for page in PAGES
        for script in blocks(page, "bash")
        for argv in commands(script)
        if argv[: len(program.split())] == program.split()
    ]


def transcripts() -> list[tuple[str, list[str]]]:
    """``(page, argv)`` of every ``$ jaxdqn ...`` line of a transcript, with ``...`` (flags the text
    elides) dropped."""
    return [
        (page.relative_to(ROOT).as_posix(), [token for token in shlex.split(line, comments=True)[1:] if token != "..."])
        for page in PAGES
        for line in page.read_text().splitlines()
        if line.lstrip().startswith("$ jaxdqn ")
    ]


JAXDQN = documented("jaxdqn") + transcripts()
SPAN = re.compile(r"(?<!`)`([^`]+)`(?!`)")
CONFIG_FLAG = re.compile(r"--[a-z][a-z0-9-]*\.[a-z0-9.-]+")  # a flag of a TrainConfig section: --loop.train-freq


def is_placeholder(token: str) -> bool:
    """A token that stands for values (``N``, ``DIR``, ``HOST:PORT``, ``{a,b}``, ``...``, ``>``)."""
    return bool(re.fullmatch(r"[A-Z][A-Z0-9_:]*|.*[{}<>].*|.*\.\.\..*", token))


def inline_spans() -> list[tuple[str, list[str]]]:
    """``(page, tokens)`` of every inline code span of the pages' text (fenced blocks left out)."""
    found = []
    for page in PAGES:
        text = BLOCK.sub("", page.read_text())
        for span in SPAN.findall(text):
            try:
                tokens = shlex.split(span)
            except ValueError:  # an unbalanced quote: no command line
                continue
            if tokens:
                found.append((page.relative_to(ROOT).as_posix(), tokens))
    return found


def inline_command_lines() -> list[tuple[str, list[str]]]:
    """``(page, argv)`` of the inline spans that are whole command lines to parse: ``jaxdqn`` with
    a command and flags, or config flags with values (parsed as ``jaxdqn train ...``), none of
    them placeholders (``--preset NAME``) and no ``--help``."""
    found = []
    for page, tokens in inline_spans():
        if any(is_placeholder(token) for token in tokens) or "--help" in tokens:
            continue
        if tokens[0] == "jaxdqn" and len(tokens) >= 3:
            found.append((page, tokens))
        elif CONFIG_FLAG.fullmatch(tokens[0]) and any(not token.startswith("--") for token in tokens):
            found.append((page, ["jaxdqn", "train", *tokens]))
    return found


INLINE = inline_command_lines()
PYTHON = [(page, argv) for page, argv in documented("python") if argv[1:2] != ["-m"]]
PIP = documented("python -m pip") + documented("pip")


def test_the_pages_document_commands_of_every_kind():
    named = {argv[1] for _, argv in JAXDQN}
    assert {"train", "sweep", "tabular", "eval", "plot", "compare", "doctor"} <= named
    assert len(JAXDQN) >= 30 and PYTHON and PIP


@pytest.mark.parametrize(("page", "argv"), JAXDQN, ids=[f"{p}: {' '.join(a)[:70]}" for p, a in JAXDQN])
def test_every_documented_jaxdqn_command_parses(page, argv):
    try:
        command, parsed = cli.parse_command(argv[1:])
    except SystemExit as exit_:  # a flag error: argparse or tyro printed it
        pytest.fail(f"{page}: `{' '.join(argv)}` does not parse (exit status {exit_.code})")
    assert command == argv[1] and parsed is not None


@pytest.mark.parametrize(("page", "argv"), INLINE, ids=[f"{p}: {' '.join(a)[:70]}" for p, a in INLINE])
def test_every_inline_command_line_parses(page, argv):
    try:
        command, parsed = cli.parse_command(argv[1:])
    except SystemExit as exit_:
        pytest.fail(f"{page}: inline `{' '.join(argv)}` does not parse (exit status {exit_.code})")
    assert command == argv[1] and parsed is not None


@functools.cache
def train_flags() -> set[str]:
    """Every flag ``jaxdqn train --help`` names."""
    return set(re.findall(r"--[a-z][a-z0-9.-]*[a-z0-9]", load_hooks().command_help("train")))


def test_every_config_flag_the_text_names_is_a_flag():
    named = [(page, token) for page, tokens in inline_spans() for token in tokens if CONFIG_FLAG.fullmatch(token)]
    assert len(named) > 50 and "--loop.no-host-acting" in train_flags()
    unknown = [(page, token) for page, token in named if token not in train_flags()]
    assert not unknown, f"flags that jaxdqn train --help does not list: {unknown}"


def test_the_inline_checks_catch_a_flag_the_command_line_refuses():
    assert is_placeholder("N") and is_placeholder("HOST:PORT") and is_placeholder("{huber,l2}")
    assert not is_placeholder("False") and not is_placeholder("1e-3")
    assert len(INLINE) >= 20 and ("docs/debugging.md", ["jaxdqn", "train", "--agent.tau", "0.005"]) in INLINE
    with pytest.raises(SystemExit):
        cli.parse_command(["train", "--loop.host-acting", "False"])  # what docs/performance.md once said


def test_parse_command_refuses_what_the_command_line_refuses(capsys):
    with pytest.raises(SystemExit):
        cli.parse_command(["train", "--replay.n-stepp", "3"])
    assert "--replay.n-step INT" in capsys.readouterr().err  # tyro names the flag meant
    with pytest.raises(SystemExit):
        cli.parse_command(["train", "--replay.gamma", "1.5"])
    assert "gamma=1.5 is invalid" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown command"):
        cli.parse_command(["trian"])
    with pytest.raises(ValueError, match="--resume continues a run"):
        cli.parse_command(["train", "--resume", "runs/x", "--num-seeds", "4"])
    with pytest.raises(ValueError, match="needs --grid"):
        cli.parse_command(["sweep", "--preset", "cartpole"])


def test_every_documented_python_script_exists():
    for page, argv in PYTHON:
        script = next(token for token in argv[1:] if not token.startswith("-"))
        assert (ROOT / script).is_file(), f"{page}: `{' '.join(argv)}` runs {script}, which does not exist"


def test_every_documented_install_names_declared_extras():
    declared = set(importlib.metadata.metadata("jaxdqn").get_all("Provides-Extra"))
    for page, argv in PIP:
        for token in argv:
            for extras in re.findall(r"^\.\[([\w,-]+)\]$", token):
                unknown = set(extras.split(",")) - declared
                assert not unknown, f"{page}: `{' '.join(argv)}` names extras {unknown} that pyproject.toml lacks"


def test_every_python_block_compiles():
    for page in PAGES:
        for number, snippet in enumerate(blocks(page, "python")):
            compile(snippet, f"{page.name} python block {number}", "exec")


def load_hooks():
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_site_links_point_at_the_files_the_repository_links_point_at():
    hooks = load_hooks()
    rewrite = hooks.rewrite_links
    assert rewrite("![f](../benchmarks/plots/red_flags.png)", "debugging.md") == "![f](benchmarks/plots/red_flags.png)"
    assert rewrite("[r](../../benchmarks/RESULTS.md#speed)", "methods/c51.md") == "[r](../benchmarks/RESULTS.md#speed)"
    assert rewrite("[d](../docs/debugging.md)", "benchmarks/RESULTS.md") == "[d](../debugging.md)"
    assert rewrite("[m](methods/dqn.md#flags)", "index.md") == "[m](methods/dqn.md#flags)"
    assert rewrite("[a](https://example.org/x.md)", "index.md") == "[a](https://example.org/x.md)"
    assert rewrite("[s](../jaxdqn/core.py)", "index.md") == "[s](../jaxdqn/core.py)"  # left for MkDocs to report


def test_the_site_holds_every_page_and_plot_its_pages_link():
    """What ``mkdocs build --strict`` refuses, found here: a page of the site (``docs/``, the
    mirrored benchmark pages) linking a repository file the site does not hold."""
    hooks = load_hooks()
    site_pages = [page for page in PAGES if hooks.site_path(page.relative_to(ROOT).as_posix()) is not None]
    assert ROOT / "benchmarks" / "RESULTS.md" in site_pages
    for page in site_pages:
        for _, target, _, _ in hooks.LINK.findall(page.read_text()):
            if "://" in target or target.startswith(("/", "mailto:")) or not target.endswith((".md", ".png")):
                continue
            repository = (page.parent / target).resolve().relative_to(ROOT).as_posix()
            assert (ROOT / repository).is_file(), f"{page.relative_to(ROOT)} links {target}: no such file"
            assert hooks.site_path(repository) is not None, f"{page.relative_to(ROOT)} links {target}: not in the site"


def test_the_site_holds_every_plot_the_results_page_shows():
    results = (ROOT / "benchmarks" / "RESULTS.md").read_text()
    for target in re.findall(r"\]\(((?:plots)/[^)]+)\)", results):
        assert (ROOT / "benchmarks" / target).is_file(), target


def test_the_command_line_reference_is_the_command_lines_help():
    """``docs/cli.md`` holds ``jaxdqn ARGS --help`` under each marker (so it reads on GitHub);
    compared without tyro's box drawing and line breaks, so a tyro that draws or wraps
    differently passes, while any flag or help text that changed fails."""
    hooks = load_hooks()
    page = hooks.CLI_PAGE.read_text()
    markers = hooks.HELP_BLOCK.findall(page)
    assert markers == ["", "train", "train --resume DIR", "sweep", "tabular", "eval", "plot", "compare", "doctor"]
    assert all(match.group(0).count("```") == 2 for match in hooks.HELP_BLOCK.finditer(page)), "a marker has no block"

    def words(markdown: str) -> list[str]:
        return re.sub(r"[│╭╮╰╯─]", " ", markdown).split()

    assert words(hooks.render_cli_page(page)) == words(page), "docs/cli.md is out of date: run python docs/hooks.py"
