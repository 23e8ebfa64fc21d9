"""`ngp data info` and `ngp data synth`."""

from __future__ import annotations

import json
import math

import pytest
from data_helpers import make_blender, orbit_poses, pattern, write_png

from ngpkit.cli import main


def run_json(capsys, *argv) -> dict:
    assert main(["data", "info", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_blender(tmp_path, capsys):
    make_blender(tmp_path, {"train": 3, "val": 2}, size=(8, 6), angle_x=0.8)
    info = run_json(capsys, tmp_path)
    f = 0.5 * 8 / math.tan(0.4)
    assert info["format"] == "blender"
    assert info["splits"] == {"train": 3, "val": 2} and info["views"] == 5
    assert (info["width"], info["height"]) == (8, 6)
    assert info["fl_x"] == pytest.approx(f) and info["fl_y"] == pytest.approx(f)
    assert (info["cx"], info["cy"]) == (4.0, 3.0)
    assert info["camera_model"] == "pinhole" and info["distortion"] == {}
    assert info["aabb"] == [[-1.5] * 3, [1.5] * 3]
    assert info["near"] == [2.0, 2.0] and info["far"] == [6.0, 6.0]
    assert info["background"] == "white" and info["kind"] == "object" and info["channels"] == 4
    assert info["masks"] is None

    half = run_json(capsys, tmp_path, "--downscale", "2")
    assert (half["width"], half["height"]) == (4, 3) and half["fl_x"] == pytest.approx(f / 2)


def test_info_json_distortion_names(tmp_path, capsys):
    poses = orbit_poses(9)
    frames = []
    for i in range(9):
        write_png(tmp_path / "img" / f"{i}.png", pattern(6, 8, 3, i))
        frames.append({"file_path": f"img/{i}.png", "transform_matrix": poses[i].tolist()})
    data = {"fl_x": 9.0, "fl_y": 9.5, "cx": 4.0, "cy": 3.0, "w": 8, "h": 6, "k1": 0.1, "k2": -0.01, "p1": 0.002, "p2": -0.003, "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    info = run_json(capsys, tmp_path)
    assert info["format"] == "instant-ngp" and info["splits"] == {"train": 7, "test": 2}
    assert info["camera_model"] == "opencv"
    assert info["distortion"] == pytest.approx({"k1": 0.1, "k2": -0.01, "p1": 0.002, "p2": -0.003, "k3": 0.0})
    data["is_fisheye"] = True
    data["k3"], data["k4"] = 0.004, -0.0005
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    info = run_json(capsys, tmp_path)
    assert info["camera_model"] == "opencv_fisheye"
    assert info["distortion"] == pytest.approx({"k1": 0.1, "k2": -0.01, "k3": 0.004, "k4": -0.0005})


def test_info_text(tmp_path, capsys):
    make_blender(tmp_path, {"train": 2, "test": 1}, size=(8, 6))
    assert main(["data", "info", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "format      blender" in out
    assert "views       3: train 2, test 1" in out
    assert "resolution  8x6, 4 channels" in out
    assert "distortion: none" in out


def test_info_errors_are_one_line(tmp_path, capsys):
    make_blender(tmp_path, {"train": 2})
    (tmp_path / "train" / "r_1.png").unlink()
    assert main(["data", "info", str(tmp_path), "--strict"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("ngp: error: ") and "transforms_train.json: frame 1: image not found" in err
    assert main(["data", "info", str(tmp_path / "missing")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["data", "info", str(tmp_path), "--downscale", "0"])


def test_synth_then_info(tmp_path, capsys):
    out = tmp_path / "synthetic"
    assert main(["data", "synth", str(out), "--res", "16", "--views", "6", "--seed", "2"]) == 0
    assert str(out) in capsys.readouterr().out
    info = run_json(capsys, out)
    assert info["format"] == "blender" and info["views"] == 6
    assert sum(info["splits"].values()) == 6 and set(info["splits"]) == {"train", "val", "test"}
    assert (info["width"], info["height"]) == (16, 16)
    assert info["fl_x"] == pytest.approx(8 / math.tan(0.5 * 0.6911112070083618), rel=1e-6)
