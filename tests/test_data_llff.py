"""LLFF reader: axis conversion, folder choice by downscale, focal scaling, bounds, splits."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from data_helpers import make_llff

from ngpkit.cameras import Normalization
from ngpkit.data import detect_format, load_scene
from ngpkit.data.images import downscale
from ngpkit.data.llff import llff_to_opengl
from ngpkit.errors import DatasetError

HWF = (24.0, 32.0, 40.0)  # full-resolution height, width, focal


def llff_pose(right, up, centre) -> np.ndarray:
    """3x4 LLFF pose (columns down, right, back, centre) of a camera with these OpenGL axes."""
    right, up = np.asarray(right, float), np.asarray(up, float)
    back = np.cross(right, up)
    return np.stack([-up, right, back, np.asarray(centre, float)], axis=1)


def poses(n: int) -> np.ndarray:
    out = []
    for i in range(n):
        a = 0.03 * (i - n / 2)  # viewing axes within a few degrees: a forward-facing capture
        right = [np.cos(a), 0.0, -np.sin(a)]
        out.append(llff_pose(right, [0.0, 1.0, 0.0], [0.2 * i, 0.1 * i, 0.0]))
    return np.stack(out)


def test_axis_conversion_on_hand_made_pose():
    # A camera whose down, right and back axes are world -z, +x and +y.
    down, right, back, centre = [0, 0, -1], [1, 0, 0], [0, 1, 0], [1, 2, 3]
    pose = np.array([down, right, back, centre], dtype=float).T[None]
    c2w = llff_to_opengl(pose)[0]
    np.testing.assert_array_equal(c2w[:, 0], right)  # x: right
    np.testing.assert_array_equal(c2w[:, 1], [0, 0, 1])  # y: up = -down
    np.testing.assert_array_equal(c2w[:, 2], back)  # z: back
    np.testing.assert_array_equal(c2w[:, 3], centre)


def test_llff_scene_projection_bounds_and_splits(tmp_path):
    n = 10
    p = poses(n)
    bounds = np.stack([np.linspace(2.0, 3.0, n), np.linspace(20.0, 30.0, n)], axis=1)
    images = make_llff(tmp_path, p, bounds, HWF, {"images_4": (8, 6)})
    assert detect_format(tmp_path) == "llff"
    scene = load_scene(tmp_path, downscale=4)
    assert scene.format == "llff" and scene.kind == "forward-facing" and len(scene) == n
    assert scene.background == "none" and scene.extent_scale is None  # bounded by kind, not by the bounds
    assert scene.splits["test"].tolist() == [0, 8]
    assert scene.splits["train"].tolist() == [1, 2, 3, 4, 5, 6, 7, 9]
    assert scene.names[0] == "IMG_0000"
    np.testing.assert_array_equal(scene.images[3], images["images_4"][3])
    c = scene.cameras
    assert c.fx.tolist() == pytest.approx([10.0] * n) and c.fy.tolist() == pytest.approx([10.0] * n)
    assert c.cx.tolist() == [4.0] * n and c.cy.tolist() == [3.0] * n
    np.testing.assert_allclose(scene.near, bounds[:, 0], rtol=1e-6)
    np.testing.assert_allclose(scene.far, bounds[:, 1], rtol=1e-6)
    assert scene.meta["image_folder"] == "images_4"
    # Semantics of the LLFF axes: a point d in front, a to the right and b below the centre of
    # camera 5 lands at pixel (cx + f a / d, cy + f b / d) with OpenGL camera conventions.
    d, a, b = 5.0, 0.7, -0.4
    down, right, back, centre = p[5].T
    x_world = centre - d * back + a * right + b * down
    m = c.c2w[5].double().numpy()
    x_cam = m[:3, :3].T @ (x_world - m[:3, 3])
    u = c.cx[5].item() + c.fx[5].item() * x_cam[0] / -x_cam[2]
    v = c.cy[5].item() - c.fy[5].item() * x_cam[1] / -x_cam[2]
    assert (u, v) == pytest.approx((4.0 + 10.0 * a / d, 3.0 + 10.0 * b / d), abs=1e-5)
    # The aabb is the box of the cameras and their frusta between near and far: the camera centres
    # and the image corners (pixel edges of the 8x6 images, focal 10) at both depths of every view.
    points = []
    for i in range(n):
        m = c.c2w[i].double().numpy()
        points.append(m[:3, 3])
        for depth in bounds[i]:
            for px, py in ((0, 0), (8, 0), (0, 6), (8, 6)):
                d_cam = np.array([(px - 4.0) / 10.0, -(py - 3.0) / 10.0, -1.0])
                points.append(m[:3, 3] + depth * (m[:3, :3] @ d_cam))
    points = np.stack(points)
    np.testing.assert_allclose(scene.aabb, [points.min(axis=0), points.max(axis=0)], rtol=1e-5, atol=1e-5)


def test_folder_choice_and_extra_downscale(tmp_path):
    p = poses(3)
    bounds = np.tile([2.0, 10.0], (3, 1))
    images = make_llff(tmp_path, p, bounds, HWF, {"images_4": (8, 6), "images": (32, 24)})
    s8 = load_scene(tmp_path, downscale=8)  # from images_4, halved
    assert s8.meta["image_folder"] == "images_4"
    np.testing.assert_array_equal(s8.images[1], downscale(images["images_4"][1], 2))
    assert s8.cameras.fx.tolist() == pytest.approx([5.0] * 3) and s8.cameras.cx.tolist() == [2.0] * 3
    s2 = load_scene(tmp_path, downscale=2)  # from images, halved
    assert s2.meta["image_folder"] == "images" and s2.images[0].shape == (12, 16, 3)
    assert s2.cameras.fx.tolist() == pytest.approx([20.0] * 3)
    s1 = load_scene(tmp_path)
    assert s1.cameras.fx.tolist() == pytest.approx([40.0] * 3) and s1.images[0].shape == (24, 32, 3)


def test_missing_folder_for_downscale(tmp_path):
    make_llff(tmp_path, poses(2), np.tile([2.0, 10.0], (2, 1)), HWF, {"images_4": (8, 6), "images_8": (4, 3)})
    with pytest.raises(DatasetError, match=r"no image folder for downscale 2 .*images_4, images_8"):
        load_scene(tmp_path, downscale=2)


def test_llff_image_count_and_bad_rows(tmp_path):
    p = poses(3)
    make_llff(tmp_path, p, np.tile([2.0, 10.0], (3, 1)), HWF, {"images_4": (8, 6)})
    (tmp_path / "images_4" / "IMG_0002.png").unlink()
    with pytest.raises(DatasetError, match=r"images_4: 2 images but poses_bounds.npy has 3 poses"):
        load_scene(tmp_path, downscale=4)
    arr = np.load(tmp_path / "poses_bounds.npy")
    np.save(tmp_path / "poses_bounds.npy", arr[:, :16])
    with pytest.raises(DatasetError, match=r"poses_bounds.npy: expected an N x 17 array"):
        load_scene(tmp_path, downscale=4)
    arr[1, 3] = np.nan
    np.save(tmp_path / "poses_bounds.npy", arr)
    with pytest.raises(DatasetError, match=r"poses_bounds.npy: view 1: .*NaN"):
        load_scene(tmp_path, downscale=4)
    arr[1, 3] = 0.0
    arr[2, 16] = arr[2, 15] / 2
    np.save(tmp_path / "poses_bounds.npy", arr)
    with pytest.raises(DatasetError, match=r"poses_bounds.npy: view 2: near/far"):
        load_scene(tmp_path, downscale=4)


def random_normalization(rng) -> Normalization:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    return Normalization(
        scale=float(rng.uniform(0.2, 3.0)),
        offset=tuple(rng.normal(size=3).tolist()),
        rotation=tuple(tuple(r) for r in q.tolist()),
    )


def test_normalization_rotation_matrix_and_composition():
    rng = np.random.default_rng(7)
    a, b = random_normalization(rng), random_normalization(rng)
    c2w = torch.tensor(llff_to_opengl(poses(4)))
    c2w = torch.cat([c2w, torch.tensor([[[0.0, 0.0, 0.0, 1.0]]], dtype=c2w.dtype).expand(4, 1, 4)], dim=1)
    out = a.apply_to_c2w(c2w)
    rot = np.array(a.rotation)
    for i in range(4):
        m = c2w[i].numpy()
        np.testing.assert_allclose(out[i, :3, :3].numpy(), rot @ m[:3, :3], atol=1e-12)  # axes rotate, unscaled
        np.testing.assert_allclose(out[i, :3, 3].numpy(), a.scale * rot @ m[:3, 3] + np.array(a.offset), atol=1e-12)
        np.testing.assert_allclose((a.matrix() @ c2w[i, :, 3]).numpy()[:3], out[i, :3, 3].numpy(), atol=1e-12)
    np.testing.assert_allclose(a.then(b).apply_to_c2w(c2w).numpy(), b.apply_to_c2w(out).numpy(), atol=1e-10)
    back = Normalization.from_dict(json.loads(json.dumps(a.to_dict())))
    assert back == a
    assert Normalization.from_dict({"scale": 2.0, "offset": [0, 0, 1]}).rotation == Normalization().rotation
