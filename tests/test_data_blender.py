"""Blender / nerf_synthetic reader on tiny generated scenes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from data_helpers import make_blender, pattern, write_png

from ngpkit.cameras import PINHOLE
from ngpkit.data import detect_format, load_scene
from ngpkit.data.images import downscale
from ngpkit.errors import DatasetError


@pytest.mark.parametrize("with_extension", [False, True])
def test_blender_views_poses_and_focal(tmp_path, with_extension):
    written = make_blender(tmp_path, {"train": 3, "val": 2, "test": 2}, size=(8, 6), angle_x=0.8, with_extension=with_extension)
    assert detect_format(tmp_path) == "blender"
    scene = load_scene(tmp_path)
    assert scene.format == "blender"
    assert len(scene) == 7
    assert {k: v.tolist() for k, v in scene.splits.items()} == {"train": [0, 1, 2], "val": [3, 4], "test": [5, 6]}
    assert all(v.dtype == np.int64 for v in scene.splits.values())
    assert scene.names[:4] == ["train/r_0", "train/r_1", "train/r_2", "val/r_0"]
    expected_f = 0.5 * 8 / math.tan(0.5 * 0.8)
    cams = scene.cameras
    assert cams.fx.tolist() == pytest.approx([expected_f] * 7)
    assert cams.fy.tolist() == pytest.approx([expected_f] * 7)
    assert cams.cx.tolist() == [4.0] * 7 and cams.cy.tolist() == [3.0] * 7
    assert cams.width.tolist() == [8] * 7 and cams.height.tolist() == [6] * 7
    assert cams.model.tolist() == [PINHOLE] * 7
    assert float(cams.dist.abs().max()) == 0.0
    order = [(s, i) for s in ("train", "val", "test") for i in range(len(written[s]["poses"]))]
    for view, (split, i) in enumerate(order):
        np.testing.assert_allclose(cams.c2w[view].numpy(), written[split]["poses"][i], atol=1e-6)
        assert scene.images[view].dtype == np.uint8 and scene.images[view].shape == (6, 8, 4)
        assert scene.images[view].flags.writeable
        np.testing.assert_array_equal(scene.images[view], written[split]["images"][i])
    assert scene.background == "white" and scene.kind == "object" and scene.extent_scale == 1.0
    assert scene.near.tolist() == [2.0] * 7 and scene.far.tolist() == [6.0] * 7
    np.testing.assert_array_equal(scene.aabb, [[-1.5] * 3, [1.5] * 3])


def test_blender_white_composite(tmp_path):
    written = make_blender(tmp_path, {"train": 1}, size=(4, 4))
    scene = load_scene(tmp_path)
    rgba = written["train"]["images"][0].astype(np.float32) / 255
    expected = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    np.testing.assert_allclose(scene.image_float(0), expected, atol=1e-6)


def test_downscale_is_premultiplied_box_average():
    img = pattern(6, 9, 4, seed=3)
    out = downscale(img, 3)
    assert out.shape == (2, 3, 4) and out.dtype == np.uint8
    for y in range(2):
        for x in range(3):
            box = img[3 * y : 3 * y + 3, 3 * x : 3 * x + 3].reshape(-1, 4).astype(np.float64)
            a = box[:, 3]
            assert out[y, x, 3] == int(np.floor(a.mean() + 0.5))
            if a.sum() > 0:
                rgb = (box[:, :3] * a[:, None]).sum(0) / a.sum()
                np.testing.assert_allclose(out[y, x, :3], rgb, atol=0.5 + 1e-9)
    # Composited over white, the downscaled image equals the box average of the composited input.
    f = img.astype(np.float64) / 255
    comp = f[..., :3] * f[..., 3:] + (1 - f[..., 3:])
    comp_avg = comp.reshape(2, 3, 3, 3, 3).mean(axis=(1, 3))
    g = out.astype(np.float64) / 255
    np.testing.assert_allclose(g[..., :3] * g[..., 3:] + (1 - g[..., 3:]), comp_avg, atol=2.5 / 255)


def test_downscale_rgb_crops_remainder():
    img = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    out = downscale(img, 2)
    assert out.shape == (2, 3, 3)
    expected = img[:4, :6].astype(np.float64).reshape(2, 2, 3, 2, 3).mean(axis=(1, 3))
    assert out.dtype == np.uint8
    np.testing.assert_allclose(out, expected, atol=1.0)
    rng = np.random.default_rng(0)
    for k in (3, 4):
        img = rng.integers(0, 256, size=(13, 17, 3), dtype=np.uint8)
        out = downscale(img, k)
        h, w = 13 // k, 17 // k
        assert out.shape == (h, w, 3)
        np.testing.assert_allclose(out, img[: h * k, : w * k].astype(np.float64).reshape(h, k, w, k, 3).mean(axis=(1, 3)), atol=1.0)


def test_blender_downscale_scales_intrinsics(tmp_path):
    written = make_blender(tmp_path, {"train": 2}, size=(8, 6), angle_x=1.1)
    full = load_scene(tmp_path)
    half = load_scene(tmp_path, downscale=2)
    assert half.images[0].shape == (3, 4, 4)
    np.testing.assert_array_equal(half.images[1], downscale(written["train"]["images"][1], 2))
    for name in ("fx", "fy", "cx", "cy"):
        np.testing.assert_allclose(getattr(half.cameras, name), getattr(full.cameras, name) / 2)
    assert half.cameras.width.tolist() == [4, 4] and half.cameras.height.tolist() == [3, 3]
    assert half.meta["downscale"] == 2


def test_blender_grey_and_rgb_images_become_three_channels(tmp_path):
    make_blender(tmp_path, {"train": 2}, size=(4, 4))
    grey = np.arange(16, dtype=np.uint8).reshape(4, 4) * 10
    write_png(tmp_path / "train" / "r_0.png", grey)
    scene = load_scene(tmp_path)
    assert scene.images[0].shape == (4, 4, 3)
    np.testing.assert_array_equal(scene.images[0], np.repeat(grey[..., None], 3, axis=2))
    assert scene.images[1].shape == (4, 4, 4)


def add_depths(root, split, n, shape, seed=0):
    path = root / f"transforms_{split}.json"
    data = json.loads(path.read_text())
    rng = np.random.default_rng(seed)
    depths = []
    for i in range(n):
        depth = rng.uniform(2.0, 5.0, size=shape).astype(np.float32)
        depth[0, 0] = 0.0  # a miss
        np.save(root / split / f"r_{i}_depth.npy", depth)
        data["frames"][i]["depth_path"] = f"./{split}/r_{i}_depth.npy"
        depths.append(depth)
    data["depth_type"] = "ray_distance"
    path.write_text(json.dumps(data))
    return depths


def test_blender_depth_maps(tmp_path):
    make_blender(tmp_path, {"train": 2, "val": 1}, size=(8, 6))
    depths = add_depths(tmp_path, "train", 2, (6, 8)) + add_depths(tmp_path, "val", 1, (6, 8), seed=1)
    scene = load_scene(tmp_path)
    assert scene.depths is not None and len(scene.depths) == 3
    for got, want in zip(scene.depths, depths):
        np.testing.assert_array_equal(got, want)
    assert scene.meta["depth_type"] == {"train": "ray_distance", "val": "ray_distance"}
    half = load_scene(tmp_path, downscale=2)
    d = depths[0]
    assert half.depths[0].shape == (3, 4)
    assert half.depths[0][0, 0] == pytest.approx((d[0, 1] + d[1, 0] + d[1, 1]) / 3)  # the miss is left out
    assert half.depths[0][2, 3] == pytest.approx(d[4:6, 6:8].mean())


def test_blender_depth_partial_or_missing(tmp_path):
    make_blender(tmp_path, {"train": 2, "val": 1}, size=(8, 6))
    add_depths(tmp_path, "train", 2, (6, 8))
    with pytest.warns(UserWarning, match=r"only 2 of 3 views have a depth map"):
        scene = load_scene(tmp_path)
    assert scene.depths is None
    (tmp_path / "train" / "r_1_depth.npy").unlink()
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 1: depth_path '\./train/r_1_depth.npy' is not an existing"):
        load_scene(tmp_path)
