"""What a scene is, from its fields: kind detection from the cameras (not the file format),
background rules in one place (the RGBA NeRF target bug), overrides, and honest splits."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from data_helpers import look_at, make_blender, make_llff
from tiny_run import build_task

from ngpkit.cameras import ndc_rays, ndc_to_distance
from ngpkit.cli import main as ngp
from ngpkit.data import load_scene
from ngpkit.data.background import composite_image, training_colors, training_targets
from ngpkit.data.kinds import detect_kind
from ngpkit.errors import DatasetError
from ngpkit.evaluation import held_out


def ring(n: int, radius: float = 4.0, height: float = 1.0) -> np.ndarray:
    return np.stack([look_at([radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n), height])
                     for k in range(n)])


def forward(n: int, spread_deg: float = 5.0) -> np.ndarray:
    """Cameras on a small grid, all looking along -z within a few degrees."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        eye = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 0.0])
        tilt = np.radians(rng.uniform(-spread_deg, spread_deg, size=2))
        target = eye + np.array([math.tan(tilt[0]), math.tan(tilt[1]), -1.0])
        out.append(look_at(eye, target, [0, 1, 0]))
    return np.stack(out)


def hemisphere(n: int) -> np.ndarray:
    """DTU-like: cameras on a cap of a sphere, all looking at the subject."""
    rng = np.random.default_rng(1)
    out = []
    for _ in range(n):
        az, el = rng.uniform(-0.8, 0.8), rng.uniform(0.3, 0.9)
        eye = 3.0 * np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
        out.append(look_at(eye))
    return np.stack(out)


def test_kind_comes_from_the_camera_layout():
    assert detect_kind(forward(12), has_alpha=False) == "forward-facing"
    assert detect_kind(hemisphere(20), has_alpha=False) == "unbounded"
    assert detect_kind(ring(16), has_alpha=False) == "unbounded"
    assert detect_kind(ring(16), has_alpha=True) == "object"


def _llff_from_opengl(c2w: np.ndarray) -> np.ndarray:
    """OpenGL (right, up, back) camera-to-world -> LLFF (down, right, back, centre) 3x4."""
    return np.stack([np.stack([-m[:3, 1], m[:3, 0], m[:3, 2], m[:3, 3]], axis=1) for m in c2w])


def test_poses_bounds_holds_forward_facing_and_360_captures(tmp_path):
    bounds = np.tile([2.0, 8.0], (12, 1))
    for name, poses, kind in (("ff", forward(12), "forward-facing"), ("360", hemisphere(12), "unbounded")):
        root = tmp_path / name
        root.mkdir()
        make_llff(root, _llff_from_opengl(poses), bounds, (6.0, 8.0, 10.0), {"images": (8, 6)})
        scene = load_scene(root)
        assert scene.format == "llff" and scene.kind == kind
        assert load_scene(root, kind="object").kind == "object"  # overridable
    with pytest.raises(DatasetError, match="scene kind 'round'"):
        load_scene(tmp_path / "ff", kind="round")


def test_data_info_prints_the_semantics(tmp_path, capsys):
    make_blender(tmp_path, {"train": 4, "val": 2})
    assert ngp(["data", "info", str(tmp_path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "object" and info["background"] == "white" and info["extent_scale"] == 1.0
    assert ngp(["data", "info", str(tmp_path), "--background", "black", "--scene-kind", "unbounded"]) == 0
    text = capsys.readouterr().out
    assert "kind        unbounded" in text and "background  black" in text


# --- background and alpha ---------------------------------------------------------------------


def _rgba_scene(root, background: str | None = None):
    """A Blender scene whose transparent pixels hold garbage colours (as real renders often do)."""
    make_blender(root, {"train": 6, "val": 2}, size=(12, 10))
    return load_scene(root, background=background)


@pytest.mark.parametrize("background", ["white", "black", "none"])
def test_training_targets_are_what_scoring_compares_against(tmp_path, background):
    scene = _rgba_scene(tmp_path, background)
    for index in range(len(scene)):
        img = scene.images[index]
        rgba = torch.from_numpy(img.astype(np.float32) / 255.0)
        colors = training_colors(background, rgba.shape[0] * rgba.shape[1], torch.Generator(), randomize=False)
        target = training_targets(rgba.reshape(-1, 4), background, colors).reshape(img.shape[0], img.shape[1], 3)
        np.testing.assert_allclose(target.numpy(), scene.image_float(index), atol=1e-6)
    if background == "none":  # alpha ignored: the stored RGB
        np.testing.assert_allclose(composite_image(scene.images[0], "none"), scene.images[0][..., :3] / 255.0, atol=1e-6)


@pytest.mark.parametrize("method", ["nerf", "ngp"])
@pytest.mark.parametrize("background", ["black", "white"])
def test_methods_train_against_the_scored_pixels(tmp_path, method, background):
    """The RGBA bug: NeRF trained on straight RGB (garbage under alpha 0) but was scored on
    rgb * alpha. Both methods' training targets must equal the scored image's pixels."""
    make_blender(tmp_path, {"train": 4, "val": 1}, size=(12, 10))
    overrides = {"background": background}
    if method == "ngp":
        overrides["random_background"] = False
    task, _ = build_task(method, tmp_path, **overrides)
    batch = task.pixel_sampler.sample(500, torch.Generator().manual_seed(0))
    target, _ = task.targets(batch, torch.Generator().manual_seed(1))
    scene = task.scene
    rows, cols = (batch.py - 0.5).long(), (batch.px - 0.5).long()
    expected = np.stack([scene.image_float(int(v))[r, c] for v, r, c in zip(batch.view, rows, cols)])
    np.testing.assert_allclose(target.numpy(), expected, atol=1e-6)
    assert (batch.rgba[:, 3] == 0).any()  # the batch does hold transparent pixels


def test_random_background_trains_over_fresh_colours(tmp_path):
    make_blender(tmp_path, {"train": 4, "val": 1}, size=(12, 10))
    task, _ = build_task("ngp", tmp_path, random_background=True)
    batch = task.pixel_sampler.sample(400, torch.Generator().manual_seed(0))
    target, bg = task.targets(batch, torch.Generator().manual_seed(1))
    clear = batch.rgba[:, 3] == 0
    torch.testing.assert_close(target[clear], bg[clear])  # transparent pixels take the random colour
    assert bg.std(0).min() > 0.2


# --- depth in NDC ------------------------------------------------------------------------------


def test_ndc_depth_converts_back_to_distance_along_the_ray():
    g = torch.Generator().manual_seed(0)
    origins = torch.randn(64, 3, generator=g, dtype=torch.float64) * 0.2
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=g, dtype=torch.float64) * 0.2
                                         + torch.tensor([0, 0, -1.0], dtype=torch.float64), dim=1) * 1.7
    distance = torch.rand(64, generator=g, dtype=torch.float64) * 20 + 2.0  # world distance from the origin
    o_ndc, d_ndc = ndc_rays(origins, dirs, 48, 64, 50.0, near=1.0)
    point = origins + dirs / dirs.norm(dim=1, keepdim=True) * distance[:, None]
    # the NDC parameter of that point: its NDC z is o'_z + t' d'_z
    z = point[:, 2]
    z_ndc = 1.0 + 2.0 / z  # NeRF appendix C with near = 1
    t_ndc = (z_ndc - o_ndc[:, 2]) / d_ndc[:, 2]
    torch.testing.assert_close(ndc_to_distance(t_ndc, origins, dirs, near=1.0), distance, rtol=1e-9, atol=1e-9)


# --- honest splits -------------------------------------------------------------------------------


def test_held_out_prefers_val_then_test_and_labels_training_views(tmp_path):
    make_blender(tmp_path / "a", {"train": 4, "val": 2, "test": 3})
    scene = load_scene(tmp_path / "a")
    assert held_out(scene).split == "val" and held_out(scene, preference=("test", "val")).split == "test"
    make_blender(tmp_path / "b", {"train": 4})
    only_train = load_scene(tmp_path / "b")
    views = held_out(only_train)
    assert views.split == "train" and not views.honest and views.label == "training views"
    with pytest.raises(Exception, match="no held-out split"):
        held_out(only_train, strict=True)


def test_a_scene_without_held_out_views_is_labelled_everywhere(tmp_path, capsys):
    make_blender(tmp_path / "scene", {"train": 5}, size=(8, 8))
    run = tmp_path / "run"
    tiny = ["--set=layers=2", "--set=width=16", "--set=skip_layer=0", "--set=n_coarse=4", "--set=n_fine=4",
            "--set=rays=32"]
    assert ngp(["train", str(tmp_path / "scene"), "--method", "nerf", *tiny, "--steps", "3", "--out", str(run),
                "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "no val or test split" in out and "training views" in out
    final = json.loads((run / "metrics.json").read_text())["final"]
    assert final["split"] == "training views"
    assert "training views" in (run / "report.md").read_text()
    assert ngp(["eval", str(run), "--strict", "--no-lpips"]) == 2
    assert "no held-out split" in capsys.readouterr().err
    assert ngp(["eval", str(run), "--no-lpips"]) == 0
    assert "scoring TRAINING views" in capsys.readouterr().out
    result = json.loads((run / "eval_train" / "metrics.json").read_text())
    assert result["label"] == "training views" and not result["held_out"]
    assert ngp(["runs", str(tmp_path)]) == 0
    assert "training views" in capsys.readouterr().out
