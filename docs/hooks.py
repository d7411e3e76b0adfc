"""MkDocs hooks that keep the site one source with the repository.

- The site mirrors the repository's folders: ``docs/X`` is the site's ``X``, and
  ``benchmarks/RESULTS.md`` with ``benchmarks/plots/`` are the site's ``benchmarks/``. So the
  results page is RESULTS.md itself, and a relative link written to work in the repository
  (``../benchmarks/plots/red_flags.png`` from ``docs/debugging.md``) is rewritten to the same file
  in the site.
- ``<!-- jaxdqn-help: ARGS -->`` on a line of its own becomes the output of ``jaxdqn ARGS --help``,
  run at build time, so the command-line reference cannot drift from the command line.
"""

from __future__ import annotations

import functools
import os
import posixpath
import re
import subprocess
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
MIRRORED = ("benchmarks/RESULTS.md", "benchmarks/plots")  # repository paths that the site also holds
HELP_MARKER = re.compile(r"^<!-- jaxdqn-help: ?(.*?) -->$", re.M)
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


@functools.cache
def command_help(args: str) -> str:
    """``jaxdqn ARGS --help`` as the command line prints it, at a fixed width."""
    environment = {**os.environ, "COLUMNS": HELP_COLUMNS, "JAX_PLATFORMS": "cpu"}
    argv = [sys.executable, "-m", "jaxdqn.cli", *args.split(), "--help"]
    done = subprocess.run(argv, capture_output=True, text=True, env=environment, cwd=REPOSITORY, timeout=300)
    if done.returncode != 0:
        raise RuntimeError(f"`jaxdqn {args} --help` failed with exit status {done.returncode}:\n{done.stderr}")
    return done.stdout.rstrip()


def on_page_markdown(markdown: str, page, config, files) -> str:
    markdown = HELP_MARKER.sub(lambda m: f"```text\n{command_help(m.group(1))}\n```", markdown)
    return rewrite_links(markdown, page.file.src_uri)
