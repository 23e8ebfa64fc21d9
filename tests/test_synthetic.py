"""The synthetic dataset: Blender format, determinism, and geometry that matches its exact SDF."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree

from ngpkit.cameras import Cameras, focal_from_fov, generate_rays
from ngpkit.data import synthetic
from ngpkit.data.synthetic import BOXES, SPHERES, box_sdf, scene_sdf, sphere_sdf, trace
from ngpkit.errors import NgpError

RES, VIEWS = 32, 10


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return synthetic.generate(tmp_path_factory.mktemp("synth") / "scene", res=RES, views=VIEWS, seed=3)


def load_split(root: Path, split: str):
    meta = json.loads((root / f"transforms_{split}.json").read_text())
    frames = meta["frames"]
    c2w = np.array([f["transform_matrix"] for f in frames])
    images = [np.array(Image.open(root / (f["file_path"] + ".png"))) for f in frames]
    depths = [np.load(root / f["depth_path"]) for f in frames]
    width = images[0].shape[1]
    focal = focal_from_fov(width, meta["camera_angle_x"])
    cams = Cameras.create(c2w, focal, focal, width / 2, images[0].shape[0] / 2, width, images[0].shape[0])
    return meta, cams, images, depths


def pixel_rays(cams: Cameras, view: int, ox: float = 0.5, oy: float = 0.5):
    """float64 rays through (col + ox, row + oy) of every pixel, [H, W, 3] numpy arrays."""
    h, w = int(cams.height[view]), int(cams.width[view])
    rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    o, d = generate_rays(cams, view, cols + ox, rows + oy)
    return o.numpy(), d.numpy()


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(dataset: Path, tmp_path: Path) -> None:
    again = synthetic.generate(tmp_path / "again", res=RES, views=VIEWS, seed=3)
    assert tree_digest(again) == tree_digest(dataset)
    other = synthetic.generate(tmp_path / "other", res=RES, views=VIEWS, seed=4)
    assert tree_digest(other) != tree_digest(dataset)


def test_blender_format(dataset: Path) -> None:
    counts = {}
    all_eyes = []
    for split in ("train", "val", "test"):
        meta, cams, images, depths = load_split(dataset, split)
        assert meta["camera_angle_x"] == pytest.approx(0.69, abs=0.01)
        assert meta["depth_type"] == "ray_distance"
        counts[split] = len(meta["frames"])
        for k, frame in enumerate(meta["frames"]):
            assert frame["file_path"] == f"./{split}/r_{k}"
            assert frame["depth_path"] == f"./{split}/r_{k}_depth.npy"
            assert Image.open(dataset / (frame["file_path"] + ".png")).mode == "RGBA"
        assert all(img.shape == (RES, RES, 4) and img.dtype == np.uint8 for img in images)
        assert all(d.shape == (RES, RES) and d.dtype == np.float32 for d in depths)
        c2w = cams.c2w.double().numpy()
        np.testing.assert_allclose(c2w[:, 3], np.tile([0, 0, 0, 1.0], (len(c2w), 1)))
        rot = c2w[:, :3, :3]
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (len(c2w), 1, 1)), atol=1e-6)
        eyes = c2w[:, :3, 3]
        np.testing.assert_allclose(np.linalg.norm(eyes, axis=1), 4.0, rtol=1e-6)
        forward = -rot[:, :, 2]  # OpenGL cameras look along -z
        np.testing.assert_allclose(forward, -eyes / 4.0, atol=1e-6)
        all_eyes.append(eyes)
    assert counts == {"train": 6, "val": 2, "test": 2}
    eyes = np.concatenate(all_eyes)
    assert len(np.unique(eyes.round(6), axis=0)) == VIEWS  # each pose in exactly one split
    assert np.mean(eyes[:, 2] > 0) >= 0.7  # mostly the upper hemisphere


def test_split_sizes() -> None:
    for views, expect in ((3, (1, 1, 1)), (24, (16, 4, 4)), (100, (70, 15, 15))):
        s = synthetic.split_views(views)
        assert (len(s["train"]), len(s["val"]), len(s["test"])) == expect
        assert sorted(np.concatenate(list(s.values())).tolist()) == list(range(views))
    with pytest.raises(NgpError, match="at least 3 views"):
        synthetic.split_views(2)


def test_depth_lies_on_the_surface(dataset: Path) -> None:
    """Pixel-centre rays built by ngpkit.cameras from the json land on the zero level set of
    scene_sdf at the stored depth, cross nothing before it, and rays with depth 0 hit nothing."""
    _, cams, _, depths = load_split(dataset, "train")
    hits = 0
    for view, depth in enumerate(depths):
        o, d = pixel_rays(cams, view)
        hit = depth > 0
        hits += int(hit.sum())
        p = o + depth[..., None].astype(np.float64) * d
        assert np.abs(scene_sdf(p[hit])).max() < 1e-3
        # before the surface (and everywhere along missed rays) the SDF stays positive
        ts = np.linspace(0.0, 1.0, 64)[:-1]
        t_end = np.where(hit, depth - 2e-3, 8.0)
        along = o[..., None, :] + (ts * t_end[..., None])[..., None] * d[..., None, :]
        assert scene_sdf(along).min() > 0
    assert 0.1 < hits / (len(depths) * RES * RES) < 0.9


def test_alpha_is_zero_on_the_background(dataset: Path) -> None:
    _, cams, images, depths = load_split(dataset, "train")
    focal = float(cams.fx[0])
    for view, (img, depth) in enumerate(zip(images, depths)):
        o, d = pixel_rays(cams, view)
        # distance from the scene centre to each centre ray, minus half a pixel's footprint at
        # the farthest the scene reaches
        miss = np.linalg.norm(np.cross(o, d), axis=-1) > synthetic._BOUND + 6.0 / focal
        assert miss.mean() > 0.2
        assert (img[miss, 3] == 0).all() and (img[miss, :3] == 0).all()
        hit = depth > 0
        interior = hit.copy()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                interior[1:-1, 1:-1] &= hit[1 + dy : RES - 1 + dy, 1 + dx : RES - 1 + dx]
        interior[[0, -1], :] = interior[:, [0, -1]] = False
        assert interior.any() and (img[interior, 3] == 255).all()


def test_colours_are_the_supersampled_trace(dataset: Path) -> None:
    """Fully covered pixels hold the mean of trace() over the 2x2 sub-pixel rays."""
    _, cams, images, _ = load_split(dataset, "val")
    img = images[0].astype(np.float64) / 255.0
    rgb_sum, cover = 0.0, 0.0
    for oy in (0.25, 0.75):
        for ox in (0.25, 0.75):
            o, d = pixel_rays(cams, 0, ox, oy)
            _, _, rgb, alpha = trace(o, d)
            rgb_sum, cover = rgb_sum + rgb, cover + alpha
    full = cover == 4
    assert full.sum() > 20
    np.testing.assert_allclose(img[full, :3], rgb_sum[full] / 4, atol=0.6 / 255)
    np.testing.assert_allclose(img[..., 3], cover / 4, atol=0.6 / 255)


def test_trace_normals_and_view_dependence() -> None:
    rng = np.random.default_rng(0)
    target = rng.uniform(-0.4, 0.4, (4000, 3))
    eye = rng.normal(size=(4000, 3))
    eye = 3.0 * eye / np.linalg.norm(eye, axis=1, keepdims=True)
    t, n, rgb, alpha = trace(eye, target - eye)
    hit = alpha == 1
    assert hit.mean() > 0.5 and np.isinf(t[~hit]).all() and (rgb[~hit] == 0).all()
    assert rgb.min() >= 0 and rgb.max() <= 1
    d = (target - eye) / np.linalg.norm(target - eye, axis=1, keepdims=True)
    p = eye[hit] + t[hit, None] * d[hit]
    # the normal is the SDF gradient (central differences), away from edges where it is undefined
    h = 1e-5
    grad = np.stack([(scene_sdf(p + h * e) - scene_sdf(p - h * e)) / (2 * h) for e in np.eye(3)], -1)
    smooth = np.abs(np.linalg.norm(grad, axis=1) - 1) < 1e-3
    smooth &= np.abs(scene_sdf(p + 1e-3 * n[hit]) - 1e-3) < 1e-6  # flat or convex neighbourhood
    assert smooth.mean() > 0.8
    np.testing.assert_allclose(n[hit][smooth], grad[smooth], atol=1e-3)
    # view dependence: one surface point seen along two directions differs in colour
    c, r, _ = SPHERES[1]
    point = c + r * synthetic.LIGHT_DIR
    rgb_a = trace(point + 2.0 * synthetic.LIGHT_DIR, -synthetic.LIGHT_DIR)[2]
    side = np.cross(synthetic.LIGHT_DIR, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    view_b = math.cos(1.0) * synthetic.LIGHT_DIR + math.sin(1.0) * side
    rgb_b = trace(point + 2.0 * view_b, -view_b)[2]
    assert np.abs(rgb_a - rgb_b).max() > 0.2


def test_primitive_sdfs_closed_form() -> None:
    c, r = np.array([0.1, -0.2, 0.3]), 0.4
    pts = np.array([[0.1, -0.2, 0.3], [0.6, -0.2, 0.3], [0.1, 0.8, 0.3]])
    np.testing.assert_allclose(sphere_sdf(pts, c, r), [-0.4, 0.1, 0.6])
    half, rot = np.array([0.3, 0.2, 0.1]), np.eye(3)
    q = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.5, 0.5], [0.0, 0.15, 0.0]])
    expect = [-0.1, 0.2, math.hypot(0.2, 0.3), math.sqrt(0.2**2 + 0.3**2 + 0.4**2), -0.05]
    np.testing.assert_allclose(box_sdf(q, np.zeros(3), half, rot), expect, atol=1e-12)
    # a rotated box: the world point along its first axis is at distance s beyond the face
    centre, half, rot, _ = BOXES[0]
    np.testing.assert_allclose(box_sdf(centre + (half[0] + 0.25) * rot[:, 0], centre, half, rot), 0.25, atol=1e-12)


def test_scene_sdf_is_the_distance_to_the_union_surface() -> None:
    """Outside the union, scene_sdf equals the distance to densely sampled surface points of the
    union (points on a primitive that lie inside no other primitive), and inside it is negative."""
    rng = np.random.default_rng(1)
    surface = []
    for c, r, _ in SPHERES:
        u = rng.normal(size=(60000, 3))
        surface.append(c + r * u / np.linalg.norm(u, axis=1, keepdims=True))
    for c, h, rot, _ in BOXES:
        u = rng.uniform(-1, 1, (90000, 3))
        axis = rng.integers(0, 3, len(u))
        u[np.arange(len(u)), axis] = np.sign(u[np.arange(len(u)), axis])
        surface.append(c + (u * h) @ rot.T)
    surface = np.concatenate(surface)
    surface = surface[scene_sdf(surface) > -1e-9]  # drop the parts buried inside other primitives
    queries = rng.uniform(-1.0, 1.0, (2000, 3))
    sdf = scene_sdf(queries)
    outside = sdf > 0.05
    assert outside.sum() > 500 and (~outside).sum() > 100
    nearest = cKDTree(surface).query(queries[outside])[0]
    np.testing.assert_allclose(sdf[outside], nearest, atol=0.01)
    centres = np.array([c for c, *_ in SPHERES] + [c for c, *_ in BOXES])
    assert (scene_sdf(centres) < 0).all()


def test_generate_is_atomic(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "data"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(NgpError, match="not a dataset"):
        synthetic.generate(target, res=8, views=3)
    assert (target / "notes.txt").read_text() == "keep me"

    out = tmp_path / "scene"
    calls = []

    def crash(*args, **kwargs):
        if calls:
            raise RuntimeError("simulated crash")
        calls.append(1)
        return real(*args, **kwargs)

    real = synthetic.render_view
    monkeypatch.setattr(synthetic, "render_view", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        synthetic.generate(out, res=8, views=3)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # no temporary left behind
    monkeypatch.setattr(synthetic, "render_view", real)
    synthetic.generate(out, res=8, views=3)
    first = tree_digest(out)
    synthetic.generate(out, res=12, views=4)  # replaces the earlier dataset
    assert tree_digest(out) != first and len(json.loads((out / "transforms_train.json").read_text())["frames"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "scene"]
