"""The documentation site stays true: its command-line reference is what the parsers print today
and names every option of every command (and every config field of every method and sampler),
and `mkdocs build --strict` passes (a broken link, a missing page or an unresolvable API entry
fails it)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from ngpkit.cli import build_parser
from ngpkit.cli_reference import leaf_parsers, reference
from ngpkit.tasks import METHOD_NAMES, get_method
from ngpkit.tasks.config import apply_overrides, field_paths, union_sections

ROOT = Path(__file__).resolve().parents[1]
CLI_PAGE = ROOT / "docs" / "cli.md"


def test_the_cli_reference_is_current():
    assert CLI_PAGE.read_text() == reference(), \
        "docs/cli.md is stale: run `python -m ngpkit.cli_reference docs/cli.md`"


def test_the_cli_reference_names_every_option_of_every_command():
    text = CLI_PAGE.read_text()
    missing = []
    for words, parser in leaf_parsers(build_parser()):
        if f"## ngp {' '.join(words)}" not in text:
            missing.append(" ".join(words))
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            missing += [f"{' '.join(words)} {o}" for o in action.option_strings if o not in text]
    for name in METHOD_NAMES:  # the config-tree commands: every field of every variant
        config = get_method(name).default_config()
        variants = [config] + [apply_overrides(config, {path: tag}) for path, (_, _, tags) in
                               union_sections(config).items() for tag in tags]
        for variant in variants:
            missing += [f"{name}: --{p.replace('_', '-')}" for p in field_paths(variant)
                        if f"--{p.replace('_', '-')}" not in text and f"--{p}" not in text]
    assert not missing, missing


def test_the_site_builds_strictly(tmp_path):
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
                            cwd=ROOT, capture_output=True, text=True, env={"NO_MKDOCS_2_WARNING": "1",
                                                                             "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "index.html").is_file() and (tmp_path / "api" / "index.html").is_file()
    assert "apply_overrides" in (tmp_path / "api" / "index.html").read_text()  # the API page was generated
