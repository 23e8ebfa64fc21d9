"""`ngp render --path file` never overwrites the camera-path file it reads: the sampled path is
saved under the output's name, or beside it when that name is the input's."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from tiny_run import make_tiny_run

from ngpkit import cli
from ngpkit.commands.render import saved_path_file


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("render-path"), steps=4)


def _hand_written(path: Path) -> str:
    text = json.dumps({"fps": 10, "frames": [{"position": [4, 0, 1], "look_at": [0, 0, 0], "time": 0.0},
                                             {"position": [0, 4, 1], "look_at": [0, 0, 0], "time": 0.3}]}, indent=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


@pytest.mark.parametrize("video", [True, False])
def test_the_input_path_file_is_never_overwritten(run_dir, tmp_path, capsys, video):
    keys = tmp_path / ("walk.cameras.json" if video else "frames/cameras.json")
    text = _hand_written(keys)
    out = tmp_path / "walk.mp4" if video else tmp_path / "frames"
    assert cli.main(["render", str(run_dir), "--path", "file", "--camera-path", str(keys), "--out", str(out),
                     "--res", "16", "--no-progress"]) == 0
    assert keys.read_text() == text  # the hand-written keyframes are untouched
    saved = tmp_path / ("walk.sampled.cameras.json" if video else "frames/cameras.sampled.json")
    assert saved_path_file(out, video, keys) == saved
    assert saved != keys and saved.is_file() and len(json.loads(saved.read_text())["frames"]) == 4
    assert f"camera path: {saved}" in capsys.readouterr().out
    # re-rendering the saved path reads it, and saves beside it in turn
    again = tmp_path / "again.mp4"
    assert cli.main(["render", str(run_dir), "--path", "file", "--camera-path", str(saved), "--out", str(again),
                     "--res", "16", "--no-progress"]) == 0
    assert (tmp_path / "again.cameras.json").is_file()


def test_saved_path_names(tmp_path):
    assert saved_path_file(tmp_path / "a.mp4", True, None) == tmp_path / "a.cameras.json"
    assert saved_path_file(tmp_path / "d", False, tmp_path / "x.json") == tmp_path / "d" / "cameras.json"
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "cameras.json").write_text("{}")
    assert saved_path_file(tmp_path / "d", False, tmp_path / "d" / "cameras.json") == tmp_path / "d" / "cameras.sampled.json"
    keys = tmp_path / "a.cameras.json"
    keys.write_text("{}")
    assert saved_path_file(tmp_path / "a.mp4", True, keys) == tmp_path / "a.sampled.cameras.json"
    link = tmp_path / "b.cameras.json"
    os.link(keys, link)  # the same file under another name
    assert saved_path_file(tmp_path / "b.mp4", True, keys) == tmp_path / "b.sampled.cameras.json"
    (tmp_path / "a.sampled.cameras.json").write_text("{}")
    assert saved_path_file(tmp_path / "a.sampled.mp4", True, tmp_path / "a.sampled.cameras.json") == \
        tmp_path / "a.sampled.sampled.cameras.json"
