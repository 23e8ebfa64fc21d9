"""instant-ngp transforms.json reader on tiny generated scenes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from data_helpers import orbit_poses, pattern, write_png

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, PINHOLE
from ngpkit.data import detect_format, load_scene
from ngpkit.errors import DatasetError


def write_ngp(root, frames_meta, size=(10, 8), channels=3, **globals_):
    """transforms.json with one image per frame; frames_meta: list of (file_path, extra keys)."""
    w, h = size
    poses = orbit_poses(len(frames_meta), seed=5)
    frames = []
    for i, (rel, extra) in enumerate(frames_meta):
        write_png((root / rel).resolve(), pattern(h, w, channels, i))
        frames.append({"file_path": rel, "transform_matrix": poses[i].tolist(), **extra})
    data = {**globals_, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(data))
    return poses, data


def test_intrinsics_distortion_and_per_frame_override(tmp_path):
    meta = [(f"images/{i:03d}.png", {}) for i in range(3)]
    meta[1] = ("images/001.png", {"fl_x": 20.0, "fl_y": 21.0, "k1": 0.0, "p2": 0.0})  # per-frame overrides
    meta[2] = ("images/002.png", {"is_fisheye": True, "k1": 0.1, "k2": -0.02, "k3": 0.003, "k4": -0.0004})
    write_ngp(tmp_path, meta, fl_x=12.0, fl_y=13.0, cx=4.5, cy=3.5, w=10, h=8, k1=0.1, k2=-0.05, p1=0.001, p2=0.002, k3=0.01)
    assert detect_format(tmp_path) == "instant-ngp"
    scene = load_scene(tmp_path)
    c = scene.cameras
    assert c.fx.tolist() == pytest.approx([12.0, 20.0, 12.0])
    assert c.fy.tolist() == pytest.approx([13.0, 21.0, 13.0])
    assert c.cx.tolist() == pytest.approx([4.5] * 3) and c.cy.tolist() == pytest.approx([3.5] * 3)
    assert c.model.tolist() == [OPENCV, OPENCV, OPENCV_FISHEYE]
    np.testing.assert_allclose(c.dist[0].numpy(), [0.1, -0.05, 0.001, 0.002, 0.01, 0.0], atol=1e-7)
    np.testing.assert_allclose(c.dist[1].numpy(), [0.0, -0.05, 0.001, 0.0, 0.01, 0.0], atol=1e-7)
    # Fisheye: k1 k2 k3 k4 in their slots, no tangential terms.
    np.testing.assert_allclose(c.dist[2].numpy(), [0.1, -0.02, 0.0, 0.0, 0.003, -0.0004], atol=1e-7)


def test_angles_give_focal_and_pinhole_without_distortion(tmp_path):
    write_ngp(tmp_path, [("a.png", {}), ("b.png", {"camera_angle_x": 1.2})], size=(10, 8), camera_angle_x=0.9, camera_angle_y=0.7)
    scene = load_scene(tmp_path)
    c = scene.cameras
    assert c.fx.tolist() == pytest.approx([5 / math.tan(0.45), 5 / math.tan(0.6)])
    assert c.fy.tolist() == pytest.approx([4 / math.tan(0.35)] * 2)
    assert c.cx.tolist() == [5.0, 5.0] and c.cy.tolist() == [4.0, 4.0]
    assert c.model.tolist() == [PINHOLE, PINHOLE]


def test_scale_offset_aabb_and_bounds(tmp_path):
    poses, _ = write_ngp(tmp_path, [(f"f{i}.png", {}) for i in range(4)], fl_x=10.0, scale=0.5, offset=[0.1, 0.2, 0.3], aabb_scale=4)
    scene = load_scene(tmp_path)
    for i, pose in enumerate(poses):
        expected = pose.copy()
        expected[:3, 3] = pose[:3, 3] * 0.5 + np.array([0.1, 0.2, 0.3])
        np.testing.assert_allclose(scene.cameras.c2w[i].numpy(), expected, atol=1e-6)
    assert scene.normalization.scale == 0.5 and scene.normalization.offset == (0.1, 0.2, 0.3)
    # the region of interest is the unit cube; the scene reaches aabb_scale times it
    np.testing.assert_allclose(scene.aabb, [[0.0] * 3, [1.0] * 3])
    assert scene.extent_scale == 4 and scene.meta["aabb_scale"] == 4
    # Bounds enclose the whole extent: from the camera to its nearest point, then its farthest corner.
    extent = np.array([[-1.5] * 3, [2.5] * 3])
    centres = scene.cameras.c2w[:, :3, 3].double().numpy()
    outside = np.maximum(np.maximum(extent[0] - centres, centres - extent[1]), 0)
    np.testing.assert_allclose(scene.near, np.maximum(np.linalg.norm(outside, axis=1), 1e-3 * np.sqrt(3) * 4), rtol=1e-5)
    assert np.all(scene.far > np.linalg.norm(centres - 0.5, axis=1))


def test_defaults_are_instant_ngp_conventions(tmp_path):
    poses, _ = write_ngp(tmp_path, [("x.png", {}), ("y.png", {})], fl_x=10.0)
    scene = load_scene(tmp_path)
    np.testing.assert_allclose(scene.cameras.c2w[0, :3, 3].numpy(), poses[0][:3, 3] * 0.33 + 0.5, atol=1e-6)
    np.testing.assert_allclose(scene.aabb, [[0.0] * 3, [1.0] * 3])
    assert scene.extent_scale == 1.0
    assert scene.background == "none"  # opaque images: nothing to composite


def test_holdout_split_by_file_path_in_any_layout(tmp_path):
    (tmp_path / "scene").mkdir()
    names = [f"../shots/day{i % 3}/img_{i:02d}.png" for i in range(17)]
    rng = np.random.default_rng(0)
    shuffled = [names[i] for i in rng.permutation(17)]
    write_ngp(tmp_path / "scene", [(n, {}) for n in shuffled], fl_x=10.0)
    with pytest.raises(DatasetError, match="outside the dataset folder"):  # ../shots is beside the scene
        load_scene(tmp_path / "scene")
    scene = load_scene(tmp_path / "scene", allow_outside_paths=True)
    assert scene.root == tmp_path / "scene"
    ordered = sorted(names)
    assert scene.names == [n[len("../") : -len(".png")] for n in ordered]
    assert scene.splits["test"].tolist() == [0, 8, 16]
    assert scene.splits["train"].tolist() == [i for i in range(17) if i % 8]
    # Each view kept its own image and pose.
    original_index = {n: i for i, n in enumerate(shuffled)}
    for view, name in enumerate(ordered):
        np.testing.assert_array_equal(scene.images[view], pattern(8, 10, 3, original_index[name]))


def test_json_file_path_and_downscale(tmp_path):
    write_ngp(tmp_path, [(f"{i}.png", {}) for i in range(3)], size=(10, 8), fl_x=12.0, fl_y=13.0, cx=4.0, cy=3.0, w=10, h=8)
    scene = load_scene(tmp_path / "transforms.json", downscale=2)
    c = scene.cameras
    assert scene.images[0].shape == (4, 5, 3)
    assert c.fx.tolist() == pytest.approx([6.0] * 3) and c.fy.tolist() == pytest.approx([6.5] * 3)
    assert c.cx.tolist() == pytest.approx([2.0] * 3) and c.cy.tolist() == pytest.approx([1.5] * 3)
    assert c.width.tolist() == [5] * 3 and c.height.tolist() == [4] * 3


def test_split_files_with_ngp_keys(tmp_path):
    poses = orbit_poses(3, seed=1)
    for split, idx in (("train", [0, 1]), ("test", [2])):
        frames = []
        for i in idx:
            write_png(tmp_path / f"{split}_{i}.png", pattern(6, 6, 4, i))
            frames.append({"file_path": f"{split}_{i}.png", "transform_matrix": poses[i].tolist()})
        data = {"fl_x": 7.0, "w": 6, "h": 6, "aabb_scale": 2, "white_transparent": True, "frames": frames}
        (tmp_path / f"transforms_{split}.json").write_text(json.dumps(data))
    assert detect_format(tmp_path) == "instant-ngp"
    scene = load_scene(tmp_path)
    assert scene.format == "instant-ngp"
    assert {k: v.tolist() for k, v in scene.splits.items()} == {"train": [0, 1], "test": [2]}
    assert scene.names == ["train/train_0", "train/train_1", "test/test_2"]
    assert scene.cameras.fx.tolist() == pytest.approx([7.0] * 3)
    assert scene.background == "white"  # white_transparent with RGBA images
    np.testing.assert_allclose(scene.aabb, [[0.0] * 3, [1.0] * 3])
    assert scene.extent_scale == 2
