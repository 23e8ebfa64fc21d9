"""The README stays true: its Python API example runs, and every option its CLI reference names
is one the command accepts."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import ngpkit
from ngpkit.cli import build_parser, main

README = Path(__file__).resolve().parents[1] / "README.md"


def section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def test_the_python_api_example_runs(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", section("Python API"), re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "README.md (Python API)", "exec"), {"__name__": "readme_example"})
    out = capsys.readouterr().out
    assert "blender object white" in out and "100 steps, validation PSNR" in out
    run = tmp_path / "api-example" / "run"
    assert (run / "scene.json").is_file() and (run / "evaluations.json").is_file()
    assert "## Evaluation (`ngp eval`)" in (run / "report.md").read_text()
    psnr = json.loads((run / "evaluations.json").read_text())["test"]["mean"]["psnr"]
    assert psnr > 11.0  # an untrained NeRF scores about 8 dB on this scene


def test_the_public_api_names_resolve():
    for name in ngpkit.__all__:
        assert getattr(ngpkit, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ngpkit.nope  # noqa: B018


def parsers() -> dict[tuple[str, ...], set[str]]:
    """Command words -> the options its argparse parser accepts."""
    found: dict[tuple[str, ...], set[str]] = {}

    def walk(parser, words):
        import argparse

        found[words] = {s for a in parser._actions for s in a.option_strings}
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, words + (name,))

    walk(build_parser(), ())
    return found


def tree_options(words: list[str], capsys) -> set[str]:
    with pytest.raises(SystemExit):
        main([*words, "--help"])
    return set(re.findall(r"--[A-Za-z0-9][\w.-]*", capsys.readouterr().out))


def test_every_option_in_the_cli_reference_exists(capsys):
    known = parsers()
    rows = re.findall(r"^\| `(ngp .*?)`(?: / `(ngp .*?)`)? \| ", section("CLI reference"), re.M)
    assert len(rows) > 20
    checked = 0
    for row in rows:
        for usage in filter(None, row):
            tokens = usage.replace("\\|", " ").split()[1:]
            words = []
            for token in tokens:
                if not re.fullmatch(r"[a-z][a-z-]*", token) or tuple(words + [token]) not in known:
                    break
                words.append(token)
            flags = {t.split("=")[0] for t in re.findall(r"--[A-Za-z0-9][\w.-]*", usage)}
            if tuple(words) in (("train",), ("image", "fit"), ("sdf", "fit")):
                accepted = tree_options(words, capsys)
            else:
                accepted = known[tuple(words)]
            missing = sorted(f for f in flags if f not in accepted)
            assert not missing, f"README: `{usage}` names {missing}, which `ngp {' '.join(words)}` does not take"
            checked += len(flags)
    assert checked > 60
