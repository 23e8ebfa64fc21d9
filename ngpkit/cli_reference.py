"""The command-line reference of the docs site (docs/cli.md), generated from the parsers
themselves: every command's `--help` (argparse's, or tyro's for the commands whose options are a
method's config tree, with each method and each of Instant-NGP's samplers), so that the page
cannot drift from the code. `python -m ngpkit.cli_reference docs/cli.md` rewrites it; a test
checks it is current and names every option."""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
from collections.abc import Iterator
from pathlib import Path

WIDTH = "100"  # columns the help is wrapped at, so the page does not depend on the terminal
# the config-tree commands' help pages: each method's, and Instant-NGP's with each sampler chosen
TREE_PAGES = (("train",), ("train", "sampler:grid"), ("train", "sampler:proposal"), ("train", "sampler:uniform"),
              ("train", "--method", "nerf"), ("image", "fit"), ("sdf", "fit"))


def leaf_parsers(parser: argparse.ArgumentParser, words: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...],
                                                                                            argparse.ArgumentParser]]:
    """(command words, parser) of every command that runs (a parser without subcommands)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield words, parser
        return
    for name, sub in subs[0].choices.items():
        yield from leaf_parsers(sub, (*words, name))


def _help_of(argv: list[str]) -> str:
    """What `ngp ARGV --help` prints."""
    from ngpkit.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        main([*argv, "--help"])
    return "\n".join(line.rstrip() for line in out.getvalue().rstrip().splitlines())


def reference() -> str:
    """The markdown of docs/cli.md."""
    from ngpkit.cli import TREE_COMMANDS, build_parser

    previous = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        parts = ["# Command-line reference", "",
                 "Generated from the parsers by `python -m ngpkit.cli_reference docs/cli.md` (a test keeps it "
                 "current). `ngp COMMAND --help` prints the same.", ""]
        tree_words = set(TREE_COMMANDS)
        pages: list[tuple[str, ...]] = []
        for words, _ in leaf_parsers(build_parser()):
            if words in tree_words:
                pages += [page for page in TREE_PAGES if page[:len(words)] == words]
            else:
                pages.append(words)
        for page in pages:
            parts += [f"## ngp {' '.join(page)}", "", "```text", _help_of(list(page)), "```", ""]
        return "\n".join(parts)
    finally:
        if previous is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = previous


def main(argv: list[str]) -> int:
    from ngpkit.runio import atomic_write_bytes

    if len(argv) != 1:
        print("usage: python -m ngpkit.cli_reference OUT.md", file=sys.stderr)
        return 2
    atomic_write_bytes(Path(argv[0]), reference().encode())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
