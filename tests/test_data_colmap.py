"""COLMAP reader: .txt and .bin models, camera models, pose conversion, bounds, splits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from data_helpers import look_at, opengl_c2w_to_colmap, pattern, write_colmap, write_png

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, PINHOLE
from ngpkit.data import detect_format, load_scene
from ngpkit.data.colmap import qvec_to_rotation
from ngpkit.data.images import downscale
from ngpkit.errors import DatasetError

W, H = 12, 10
CAMERA = (1, "PINHOLE", W, H, [11.0, 12.0, 5.5, 4.5])


def grid_points() -> np.ndarray:
    xs, ys, zs = np.meshgrid(np.linspace(-1, 3, 6), np.linspace(0, 2, 5), np.linspace(0, 1, 4), indexing="ij")
    return np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1)


def build(root, n=10, binary=False, camera=CAMERA, with_points=True, folder="sparse/0", sizes=None):
    """A COLMAP scene around the grid of points; images listed in shuffled id order."""
    xyz = grid_points()
    centre = np.array([1.0, 1.0, 0.5])
    poses = {}
    images = []
    rng = np.random.default_rng(1)
    ids = rng.permutation(n) + 1
    for k, image_id in enumerate(ids):
        a = 2 * math.pi * k / n
        c2w = look_at(centre + 6 * np.array([math.cos(a), math.sin(a), 0.3]), centre)
        name = f"view_{k:02d}.png"
        poses[name] = c2w
        q, t = opengl_c2w_to_colmap(c2w)
        seen = [(1.0, 2.0, int(pid)) for pid in range(k % 3, len(xyz), 3)] + [(0.5, 0.5, -1)]
        images.append((int(image_id), q, t, camera[0], name, seen))
        write_png(root / "images" / name, pattern(H, W, 3, k))
        for factor, (w, h) in (sizes or {}).items():
            write_png(root / f"images_{factor}" / name, pattern(h, w, 3, 50 + k))
    points = None
    if with_points:
        points = []
        for pid, p in enumerate(xyz):
            track = [(img[0], j) for img in images for j, s in enumerate(img[5]) if s[2] == pid]
            points.append((pid, p, track))
    write_colmap(root / folder, [camera], images, points, binary)
    return poses, xyz, images


def test_quaternion_closed_form():
    t = 0.7
    r = qvec_to_rotation(np.array([math.cos(t / 2), 0.0, 0.0, math.sin(t / 2)]))
    np.testing.assert_allclose(r, [[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]], atol=1e-12)
    r = qvec_to_rotation(np.array([2 * math.cos(t / 2), 2 * math.sin(t / 2), 0.0, 0.0]))  # not unit: normalised
    np.testing.assert_allclose(r, [[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]], atol=1e-12)


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_poses_projection_bounds_and_splits(tmp_path, binary):
    poses, xyz, images = build(tmp_path, binary=binary)
    assert detect_format(tmp_path) == "colmap"
    scene = load_scene(tmp_path)
    assert scene.format == "colmap" and len(scene) == 10
    assert scene.names == [f"view_{k:02d}" for k in range(10)]  # sorted by name, not by id
    assert scene.splits["test"].tolist() == [0, 8] and len(scene.splits["train"]) == 8
    np.testing.assert_array_equal(scene.images[4], pattern(H, W, 3, 4))
    c = scene.cameras
    assert c.fx.tolist() == [11.0] * 10 and c.fy.tolist() == [12.0] * 10
    assert c.cx.tolist() == [5.5] * 10 and c.cy.tolist() == [4.5] * 10
    assert c.model.tolist() == [PINHOLE] * 10
    # Normalization: robust box of the points centred at 0, largest half-extent 1.
    lo, hi = np.percentile(xyz, 0.5, axis=0), np.percentile(xyz, 99.5, axis=0)
    scale = 2.0 / (hi - lo).max()
    norm = scene.normalization
    assert norm.scale == pytest.approx(scale)
    np.testing.assert_allclose(norm.offset, -(lo + hi) / 2 * scale, atol=1e-12)
    for k in range(10):
        expected = norm.apply_to_c2w(torch.tensor(poses[f"view_{k:02d}.png"])).numpy()
        np.testing.assert_allclose(c.c2w[k].numpy(), expected, atol=1e-5)
    # Projection: a point projects to the same pixel by COLMAP's OpenCV model and by our camera.
    by_name = {img[4]: img for img in images}
    x_world = np.array([0.3, 1.7, 0.2])
    x_scene = x_world * norm.scale + np.array(norm.offset)
    for k in (0, 3, 7):
        _, q, t, _, name, seen = by_name[f"view_{k:02d}.png"]
        x_cv = qvec_to_rotation(q) @ x_world + t
        uv_colmap = (11.0 * x_cv[0] / x_cv[2] + 5.5, 12.0 * x_cv[1] / x_cv[2] + 4.5)
        m = c.c2w[k].double().numpy()
        x_gl = m[:3, :3].T @ (x_scene - m[:3, 3])
        uv_ours = (5.5 + 11.0 * x_gl[0] / -x_gl[2], 4.5 - 12.0 * x_gl[1] / -x_gl[2])
        assert uv_ours == pytest.approx(uv_colmap, abs=1e-4)
        # near/far bracket the depths of the points this view observes.
        observed = xyz[[s[2] for s in seen if s[2] >= 0]] * norm.scale + np.array(norm.offset)
        depth = -(observed - m[:3, 3]) @ m[:3, 2]
        assert scene.near[k] < depth.min() and scene.far[k] > depth.max()
        assert len(observed) > 0
    # The aabb holds the points (padded robust box).
    assert np.all(xyz * norm.scale + np.array(norm.offset) >= scene.aabb[0] - 1e-5)
    assert np.all(xyz * norm.scale + np.array(norm.offset) <= scene.aabb[1] + 1e-5)
    assert scene.meta["points3D"] == len(xyz) and scene.meta["camera_models"] == ["PINHOLE"]


def test_txt_and_bin_models_agree(tmp_path):
    build(tmp_path / "t", binary=False)
    build(tmp_path / "b", binary=True)
    a, b = load_scene(tmp_path / "t"), load_scene(tmp_path / "b")
    assert a.names == b.names
    for name in ("c2w", "fx", "fy", "cx", "cy", "dist", "model"):
        np.testing.assert_allclose(getattr(a.cameras, name).numpy(), getattr(b.cameras, name).numpy(), atol=1e-6)
    np.testing.assert_allclose(a.near, b.near, rtol=1e-6)
    np.testing.assert_allclose(a.aabb, b.aabb, rtol=1e-6)


@pytest.mark.parametrize(
    "model, params, expected",
    [
        ("SIMPLE_PINHOLE", [10.0, 6.0, 5.0], (10, 10, 6, 5, PINHOLE, [0, 0, 0, 0, 0, 0])),
        ("PINHOLE", [10.0, 11.0, 6.0, 5.0], (10, 11, 6, 5, PINHOLE, [0, 0, 0, 0, 0, 0])),
        ("SIMPLE_RADIAL", [10.0, 6.0, 5.0, 0.1], (10, 10, 6, 5, OPENCV, [0.1, 0, 0, 0, 0, 0])),
        ("RADIAL", [10.0, 6.0, 5.0, 0.1, -0.2], (10, 10, 6, 5, OPENCV, [0.1, -0.2, 0, 0, 0, 0])),
        ("OPENCV", [10.0, 11.0, 6.0, 5.0, 0.1, -0.2, 0.01, 0.02], (10, 11, 6, 5, OPENCV, [0.1, -0.2, 0.01, 0.02, 0, 0])),
        ("OPENCV_FISHEYE", [10.0, 11.0, 6.0, 5.0, 0.1, -0.2, 0.03, -0.04], (10, 11, 6, 5, OPENCV_FISHEYE, [0.1, -0.2, 0, 0, 0.03, -0.04])),
    ],
)
@pytest.mark.parametrize("binary", [False, True])
def test_camera_models(tmp_path, model, params, expected, binary):
    build(tmp_path, n=2, binary=binary, camera=(1, model, W, H, params), with_points=False)
    c = load_scene(tmp_path).cameras
    fx, fy, cx, cy, kind, dist = expected
    assert (c.fx[0].item(), c.fy[0].item(), c.cx[0].item(), c.cy[0].item()) == pytest.approx((fx, fy, cx, cy))
    assert c.model.tolist() == [kind, kind]
    np.testing.assert_allclose(c.dist[0].numpy(), dist, atol=1e-7)


def test_unknown_and_unsupported_models(tmp_path):
    build(tmp_path / "a", n=2, camera=(1, "FOV", W, H, [10.0, 10.0, 6.0, 5.0, 0.9]), with_points=False)
    with pytest.raises(DatasetError, match=r"cameras.txt: camera 1: unsupported camera model 'FOV'"):
        load_scene(tmp_path / "a")
    build(tmp_path / "b", n=2, binary=True, camera=(1, "NOT_A_MODEL", W, H, [10.0, 6.0, 5.0]), with_points=False)
    with pytest.raises(DatasetError, match=r"cameras.bin: camera 1: unknown camera model id 99"):
        load_scene(tmp_path / "b")
    build(tmp_path / "c", n=2, camera=(1, "WEIRD", W, H, [10.0, 6.0, 5.0]), with_points=False)
    with pytest.raises(DatasetError, match=r"cameras.txt: line 3: camera 1: unknown camera model 'WEIRD'"):
        load_scene(tmp_path / "c")


def test_without_points_and_other_layouts(tmp_path):
    poses, _, _ = build(tmp_path, n=9, with_points=False, folder="sparse")
    scene = load_scene(tmp_path)
    assert scene.meta["sparse"] == "sparse" and scene.meta["points3D"] == 0
    np.testing.assert_array_equal(scene.aabb, [[-1.0] * 3, [1.0] * 3])
    centres = scene.cameras.c2w[:, :3, 3].numpy()
    assert np.abs(centres).max() == pytest.approx(1.0, abs=1e-5)  # camera box normalised
    assert np.all(scene.near > 0) and np.all(scene.far > np.linalg.norm(centres, axis=1))
    assert scene.splits["test"].tolist() == [0, 8]


def test_prescaled_image_folder(tmp_path):
    build(tmp_path, n=3, sizes={2: (6, 5)})
    scene = load_scene(tmp_path, downscale=2)
    assert scene.meta["image_folder"] == "images_2"
    np.testing.assert_array_equal(scene.images[1], pattern(5, 6, 3, 51))
    c = scene.cameras
    assert c.fx.tolist() == pytest.approx([5.5] * 3) and c.fy.tolist() == pytest.approx([6.0] * 3)
    assert c.cx.tolist() == pytest.approx([2.75] * 3) and c.cy.tolist() == pytest.approx([2.25] * 3)
    # downscale 4 reads images_2 and halves again; downscale 3 area-averages images/.
    s4 = load_scene(tmp_path, downscale=4)
    np.testing.assert_array_equal(s4.images[1], downscale(pattern(5, 6, 3, 51), 2))
    s3 = load_scene(tmp_path, downscale=3)
    assert s3.meta["image_folder"] == "images" and s3.images[0].shape == (3, 4, 3)
    assert s3.cameras.fx[0].item() == pytest.approx(11.0 / 3)


def test_bad_pose_and_missing_camera(tmp_path):
    _, _, images = build(tmp_path, n=3, with_points=False)
    bad = list(images)
    bad[1] = (bad[1][0], np.zeros(4), bad[1][2], 1, bad[1][4], [])
    write_colmap(tmp_path / "sparse/0", [CAMERA], bad, None, binary=False)
    with pytest.raises(DatasetError, match=rf"images.txt: image '{bad[1][4]}': invalid pose"):
        load_scene(tmp_path)
    bad[1] = (bad[1][0], images[1][1], bad[1][2], 7, bad[1][4], [])
    write_colmap(tmp_path / "sparse/0", [CAMERA], bad, None, binary=True)
    (tmp_path / "sparse/0/images.txt").unlink()
    with pytest.raises(DatasetError, match=rf"images.bin: image '{bad[1][4]}': camera 7 is not in cameras.bin"):
        load_scene(tmp_path)


def test_truncated_binary(tmp_path):
    build(tmp_path, n=2, binary=True)
    data = (tmp_path / "sparse/0/images.bin").read_bytes()
    (tmp_path / "sparse/0/images.bin").write_bytes(data[:-10])
    with pytest.raises(DatasetError, match=r"images.bin: truncated at byte"):
        load_scene(tmp_path)


def test_image_size_must_match_camera(tmp_path):
    build(tmp_path, n=3)
    write_png(tmp_path / "images" / "view_01.png", pattern(H, W - 1, 3, 0))
    with pytest.raises(DatasetError, match=r"images.txt: image 'view_01.png': image .*view_01.png is 11x10 but the file declares 12x10"):
        load_scene(tmp_path)
    (tmp_path / "images" / "view_01.png").unlink()
    with pytest.warns(UserWarning, match=r"skipping 1 of 3 frames whose image is missing: images.txt image 'view_01.png'"):
        scene = load_scene(tmp_path)
    assert scene.names == ["view_00", "view_02"]
