"""Bad input: every reader raises DatasetError naming the file and key or frame; missing images
are skipped with one warning (or rejected with strict=True)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from data_helpers import make_blender, orbit_poses, pattern, write_png

from ngpkit.data import load_scene
from ngpkit.errors import DatasetError


def edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_malformed_json(tmp_path):
    make_blender(tmp_path, {"train": 2})
    (tmp_path / "transforms_train.json").write_text('{"camera_angle_x": 0.5, "frames": [\n  {"file_path": "a",}\n]}')
    with pytest.raises(DatasetError, match=r"transforms_train.json: malformed JSON at line 2"):
        load_scene(tmp_path)


def test_missing_transform_matrix_in_frame_3(tmp_path):
    make_blender(tmp_path, {"train": 5})
    edit_json(tmp_path / "transforms_train.json", lambda d: d["frames"][3].pop("transform_matrix"))
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 3: missing key 'transform_matrix'"):
        load_scene(tmp_path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.pop("camera_angle_x"), r"transforms_val.json: missing key 'camera_angle_x'"),
        (lambda d: d.update(camera_angle_x="wide"), r"transforms_val.json: 'camera_angle_x' must be a number"),
        (lambda d: d.update(camera_angle_x=4.0), r"transforms_val.json: frame 0: 'camera_angle_x' must be in \(0, pi\)"),
        (lambda d: d.pop("frames"), r"transforms_val.json: missing key 'frames'"),
        (lambda d: d["frames"][1].pop("file_path"), r"transforms_val.json: frame 1: missing key 'file_path'"),
        (lambda d: d["frames"][1].update(transform_matrix=[[1, 0], [0, 1]]), r"transforms_val.json: frame 1: 'transform_matrix' must be 4x4"),
        (lambda d: d["frames"][1].update(transform_matrix=[["a"] * 4] * 4), r"transforms_val.json: frame 1: 'transform_matrix' is not a numeric matrix"),
    ],
)
def test_bad_keys_name_file_and_frame(tmp_path, edit, message):
    make_blender(tmp_path, {"train": 2, "val": 2})
    edit_json(tmp_path / "transforms_val.json", edit)
    with pytest.raises(DatasetError, match=message):
        load_scene(tmp_path)


def test_nan_and_singular_poses(tmp_path):
    make_blender(tmp_path, {"train": 4})

    def nan_pose(d):
        d["frames"][2]["transform_matrix"][1][3] = float("nan")

    edit_json(tmp_path / "transforms_train.json", nan_pose)
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 2: 'transform_matrix' contains NaN"):
        load_scene(tmp_path)
    make_blender(tmp_path, {"train": 4})
    edit_json(tmp_path / "transforms_train.json", lambda d: d["frames"][1].update(transform_matrix=np.zeros((4, 4)).tolist()))
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 1: 'transform_matrix' is not invertible"):
        load_scene(tmp_path)


def test_inconsistent_image_sizes_within_split(tmp_path):
    make_blender(tmp_path, {"train": 3}, size=(8, 6))
    write_png(tmp_path / "train" / "r_2.png", pattern(6, 7, 4, 0))
    with pytest.raises(DatasetError, match=r"transforms_train.json: images of inconsistent sizes: .*r_0.png.* 8x6 .*r_2.png.* 7x6"):
        load_scene(tmp_path)


def test_declared_size_mismatch(tmp_path):
    poses = orbit_poses(2)
    frames = [{"file_path": f"{i}.png", "transform_matrix": poses[i].tolist()} for i in range(2)]
    for i in range(2):
        write_png(tmp_path / f"{i}.png", pattern(6, 8 if i == 0 else 9, 3, i))
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 5.0, "w": 8, "h": 6, "frames": frames}))
    with pytest.raises(DatasetError, match=r"transforms.json: frame 1: image .*1.png is 9x6 but the file declares 8x6"):
        load_scene(tmp_path)


def test_bad_instant_ngp_values(tmp_path):
    poses = orbit_poses(1)
    write_png(tmp_path / "0.png", pattern(4, 4, 3, 0))
    frames = [{"file_path": "0.png", "transform_matrix": poses[0].tolist(), "fl_y": "x"}]
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 5.0, "frames": frames}))
    with pytest.raises(DatasetError, match=r"transforms.json: frame 0: 'fl_y' must be a number"):
        load_scene(tmp_path)
    frames[0].pop("fl_y")
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": frames}))
    with pytest.raises(DatasetError, match=r"transforms.json: frame 0: no focal length"):
        load_scene(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 5.0, "offset": [1, 2], "frames": frames}))
    with pytest.raises(DatasetError, match=r"transforms.json: 'offset' must be a list of 3 numbers"):
        load_scene(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps([1, 2]))
    with pytest.raises(DatasetError, match=r"transforms.json: expected a JSON object"):
        load_scene(tmp_path)


def test_missing_images_warn_once_and_skip(tmp_path):
    make_blender(tmp_path, {"train": 5, "val": 3})
    for name in ("train/r_1.png", "train/r_3.png", "val/r_0.png"):
        (tmp_path / name).unlink()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = load_scene(tmp_path)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert "skipping 3 of 8 frames" in message
    assert "transforms_train.json frame 1: ./train/r_1" in message and "transforms_val.json frame 0: ./val/r_0" in message
    assert scene.names == ["train/r_0", "train/r_2", "train/r_4", "val/r_1", "val/r_2"]
    assert scene.splits["train"].tolist() == [0, 1, 2] and scene.splits["val"].tolist() == [3, 4]
    with pytest.warns(UserWarning, match=r"skipping 3 of 8 frames whose image is missing"):
        load_scene(tmp_path)


def test_the_command_line_prints_a_warning_as_one_line(tmp_path):
    """`ngp data info` on a dataset with a missing image: the warning is one line naming the
    frame, not Python's two lines of file, line number and source."""
    make_blender(tmp_path, {"train": 3, "val": 1})
    (tmp_path / "train/r_1.png").unlink()
    done = subprocess.run([sys.executable, "-m", "ngpkit.cli", "data", "info", str(tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("ngp: warning: ") and "train/r_1" in lines[0], done.stderr
    assert "warnings.warn" not in done.stderr and ".py:" not in done.stderr


def test_missing_images_strict_and_none_left(tmp_path):
    make_blender(tmp_path, {"train": 3})
    (tmp_path / "train" / "r_2.png").unlink()
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 2: image not found: ./train/r_2"):
        load_scene(tmp_path, strict=True)
    for i in range(2):
        (tmp_path / "train" / f"r_{i}.png").unlink()
    with pytest.raises(DatasetError, match=r"no usable frame: all 3 images are missing"):
        load_scene(tmp_path)


def test_corrupt_image_file(tmp_path):
    make_blender(tmp_path, {"train": 2})
    (tmp_path / "train" / "r_1.png").write_bytes(b"not a png at all")
    with pytest.raises(DatasetError, match=r"r_1.png: cannot read image"):
        load_scene(tmp_path)


def test_undetectable_folder_and_bad_arguments(tmp_path):
    with pytest.raises(DatasetError, match=r"cannot detect the dataset format"):
        load_scene(tmp_path)
    with pytest.raises(DatasetError, match=r"no such file or folder"):
        load_scene(tmp_path / "nope")
    make_blender(tmp_path, {"train": 1})
    with pytest.raises(DatasetError, match=r"unknown dataset format 'xyz'"):
        load_scene(tmp_path, format="xyz")
    with pytest.raises(DatasetError, match=r"downscale must be a positive integer"):
        load_scene(tmp_path, downscale=0)
    with pytest.raises(DatasetError, match=r"r_0.png: image of 8x6 is too small for downscale 16"):
        load_scene(tmp_path, downscale=16)
