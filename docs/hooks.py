"""MkDocs hooks that keep the site one source with the repository.

- The site mirrors the repository's folders: ``docs/X`` is the site's ``X``, and
  ``benchmarks/*.md`` (RESULTS.md and the pages it links) with ``benchmarks/plots/`` are the site's
  ``benchmarks/``. So the
  results page is RESULTS.md itself, and a relative link written to work in the repository
  (``../benchmarks/plots/red_flags.png`` from ``docs/debugging.md``) is rewritten to the same file
  in the site.
- The command-line reference ``docs/cli.md`` is committed with the output of ``jaxdqn ARGS
  --help`` under each ``<!-- jaxdqn-help: ARGS -->`` line, so that it reads on GitHub too.
  ``python docs/hooks.py`` writes those blocks afresh (``--check``: exit 1 if one differs), and
  ``tests/test_docs.py`` fails when one differs from what the command line prints.
"""

from __future__ import annotations

import contextlib
import io
import os
import posixpath
import re
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
# repository paths that the site also holds: the benchmark pages (RESULTS.md and the pages it links) and plots
BENCHMARK_PAGES = sorted(page.relative_to(REPOSITORY).as_posix() for page in (REPOSITORY / "benchmarks").glob("*.md"))
MIRRORED = (*BENCHMARK_PAGES, "benchmarks/plots")
CLI_PAGE = REPOSITORY / "docs" / "cli.md"
# a marker line and the block of help output under it (absent before the first write)
HELP_BLOCK = re.compile(r"^<!-- jaxdqn-help: ?([^\n]*?) -->\n(?:\n```text\n.*?^```\n)?", re.M | re.S)
LINK = re.compile(r"(\]\()([^)\s#]+)(#[^)\s]*)?(\))")
HELP_COLUMNS = "100"


def on_files(files, config):
    from mkdocs.structure.files import File  # imported here so that the link rules test without MkDocs

    for mirrored in MIRRORED:
        path = REPOSITORY / mirrored
        for source in sorted(path.rglob("*")) if path.is_dir() else [path]:
            if source.is_file():
                relative = source.relative_to(REPOSITORY).as_posix()
                files.append(File(relative, str(REPOSITORY), config["site_dir"], config["use_directory_urls"]))
    return files


def repository_path(site_path: str) -> str:
    """The repository path of a site path: ``benchmarks/...`` as it is, anything else under ``docs/``."""
    return site_path if site_path.startswith("benchmarks/") else f"docs/{site_path}"


def site_path(repository: str) -> str | None:
    """The site path of a repository path, or ``None`` when the site does not hold it."""
    if repository.startswith("docs/"):
        return repository.removeprefix("docs/")
    if any(repository == m or repository.startswith(f"{m}/") for m in MIRRORED):
        return repository
    return None


def rewrite_links(markdown: str, page_site_path: str) -> str:
    """Relative links written against the repository, pointed at the same files in the site."""
    page_dir = posixpath.dirname(page_site_path)
    repository_dir = posixpath.dirname(repository_path(page_site_path))

    def rewrite(match: re.Match) -> str:
        target = match.group(2)
        if "://" in target or target.startswith(("/", "mailto:")):
            return match.group(0)
        in_site = site_path(posixpath.normpath(posixpath.join(repository_dir, target)))
        if in_site is None:
            return match.group(0)  # MkDocs reports it: the site has no such file
        relative = posixpath.relpath(in_site, page_dir or ".")
        return f"{match.group(1)}{relative}{match.group(3) or ''}{match.group(4)}"

    return LINK.sub(rewrite, markdown)


def command_help(args: str) -> str:
    """``jaxdqn ARGS --help`` as the command line prints it, ``HELP_COLUMNS`` wide (run in this
    process, without trailing spaces)."""
    from jaxdqn import cli

    printed = io.TextIOWrapper(io.BytesIO(), encoding="utf-8")  # a UTF-8 pipe: tyro draws its boxes
    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_COLUMNS
    try:
        with contextlib.redirect_stdout(printed):
            status = cli.main([*args.split(), "--help"])
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    if status != 0:
        raise RuntimeError(f"`jaxdqn {args} --help` failed with exit status {status}")
    printed.seek(0)
    return "\n".join(line.rstrip() for line in printed.read().rstrip().splitlines())


def help_block(args: str) -> str:
    """A marker line of ``docs/cli.md`` and the help it stands for."""
    marker = f"<!-- jaxdqn-help: {args} -->" if args else "<!-- jaxdqn-help: -->"
    return f"{marker}\n\n```text\n{command_help(args)}\n```\n"  # a blank line: the comment is an HTML block


def render_cli_page(markdown: str) -> str:
    """``docs/cli.md``'s text with every help block written afresh."""
    return HELP_BLOCK.sub(lambda m: help_block(m.group(1)), markdown)


def on_page_markdown(markdown: str, page, config, files) -> str:
    return rewrite_links(markdown, page.file.src_uri)


def main(argv: list[str]) -> int:
    """``python docs/hooks.py``: write ``docs/cli.md``'s help blocks; ``--check``: only say
    whether they are what the command line prints (exit 1 if not)."""
    page = CLI_PAGE.read_text()
    fresh = render_cli_page(page)
    if "--check" in argv:
        print(f"{CLI_PAGE}: {'up to date' if fresh == page else 'out of date: run python docs/hooks.py'}")
        return 0 if fresh == page else 1
    CLI_PAGE.write_text(fresh)
    print(f"wrote {CLI_PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
