"""The shape of the code: no dataset format names below the tasks, the documented way to add a
dataset format works as written, and every config field has help text in `ngp train --help`."""

from __future__ import annotations

import dataclasses
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from data_helpers import orbit_poses, pattern, write_png

from ngpkit.cli import main as ngp
from ngpkit.data import formats
from ngpkit.tasks import METHOD_NAMES, get_method
from ngpkit.tasks.config import field_paths

ROOT = Path(__file__).resolve().parents[1]
FORMAT_WORDS = re.compile(r"blender|llff|colmap|nerf_synthetic|instant-ngp|instant_ngp|transforms\.json|"
                          r"poses_bounds|aabb_scale", re.IGNORECASE)


def test_no_module_below_the_tasks_names_a_dataset_format():
    offenders = []
    for package in ("tasks", "fields", "samplers", "render", "encodings", "ops"):
        for path in sorted((ROOT / "ngpkit" / package).rglob("*")):
            if path.suffix not in (".py", ".cpp", ".h", ".cu"):
                continue
            for lineno, line in enumerate(path.read_text().splitlines(), 1):
                # "Instant-NGP" names the method (the paper), not a dataset format
                if FORMAT_WORDS.search(line.replace("Instant-NGP", "")):
                    offenders.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def _doc_example(section: str) -> str:
    text = (ROOT / "docs" / "design.md").read_text()
    body = text.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", body, re.S).group(1)


def test_the_documented_new_dataset_format_is_one_file_and_one_registry_line(tmp_path, monkeypatch, capsys):
    (tmp_path / "simple_json.py").write_text(_doc_example("Adding a dataset format"))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(formats, "READERS", (*formats.READERS, "simple_json"))
    data = tmp_path / "capture"
    records = []
    for i, pose in enumerate(orbit_poses(9, seed=3)):
        write_png(data / f"img_{i}.png", pattern(6, 8, 3, i))
        records.append({"image": f"img_{i}.png", "c2w": pose.tolist(), "focal": 9.0})
    (data / "cameras.json").write_text(json.dumps({"views": records}))
    assert formats.detect_format(data) == "simple"
    scene = formats.load_scene(data)
    assert len(scene) == 9 and scene.kind == "unbounded" and scene.background == "none"
    assert scene.splits["test"].tolist() == [0, 8]
    np.testing.assert_allclose(scene.cameras.fx.numpy(), 9.0)
    assert ngp(["data", "info", str(data)]) == 0
    assert "format      simple" in capsys.readouterr().out
    del sys.modules["simple_json"]


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_every_config_field_is_a_documented_cli_option(method, capsys):
    config = get_method(method).default_config()
    with pytest.raises(SystemExit):
        ngp(["train", "--method", method, "--help"])
    help_text = re.sub(r"[\s│]+", " ", capsys.readouterr().out)
    for path in field_paths(config):
        option = "--" + path.replace("_", "-")
        assert option in help_text, option
    for section in dataclasses.fields(config):
        cls = type(getattr(config, section.name))
        for f in dataclasses.fields(cls):
            assert f"{section.name}.{f.name}" in _documented_fields(cls), f"{cls.__name__}.{f.name} has no docstring"


def _documented_fields(cls) -> set[str]:
    """'section.field' names that carry a docstring in the source of their dataclass (or its bases)."""
    import inspect

    out = set()
    for klass in cls.__mro__:
        if not dataclasses.is_dataclass(klass):
            continue
        source = inspect.getsource(klass)
        for name in re.findall(r"^\s+(\w+): .*\n\s+\"\"\"", source, re.M):
            out.add(name)
    section = {f.name: f for f in dataclasses.fields(cls)}
    return {f"{s}.{n}" for n in out if n in section for s in _sections_of(cls)}


def _sections_of(cls) -> list[str]:
    names = []
    for method in METHOD_NAMES:
        config = get_method(method).default_config()
        names += [f.name for f in dataclasses.fields(config) if type(getattr(config, f.name)) is cls]
    return names
