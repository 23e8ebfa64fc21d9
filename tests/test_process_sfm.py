"""`ngp process images` end to end on a textured synthetic scene (24 views, 160 px): every view
registers, poses match the known ones after a similarity alignment, the scene loads, and
`ngp process colmap` rewrites the same scene from the model it left."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ngpkit.cli import main
from ngpkit.data import load_scene
from ngpkit.process.evaluate import pose_errors, read_poses
from ngpkit.process.pipeline import process_images

VIEWS, RES = 24, 160


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    """A flat folder of the textured synthetic scene's images and their true OpenGL poses."""
    from ngpkit.data.synthetic import generate

    root = tmp_path_factory.mktemp("synth")
    generate(root / "synth", res=RES, views=VIEWS, textured=True)
    flat = root / "photos"
    flat.mkdir()
    poses = {}
    for split in ("train", "val", "test"):
        for stem, pose in read_poses(root / "synth" / f"transforms_{split}.json").items():
            shutil.copyfile(root / "synth" / split / f"{stem}.png", flat / f"{split}_{stem}.png")
            poses[f"{split}_{stem}"] = pose
    return flat, poses


@pytest.fixture(scope="module")
def processed(capture, tmp_path_factory) -> tuple[Path, dict]:
    photos, _ = capture
    out = tmp_path_factory.mktemp("scene") / "scene"
    report = process_images(photos, out, progress=False)
    return out, report


def test_all_views_register_with_small_pose_errors(capture, processed) -> None:
    _, truth = capture
    out, report = processed
    assert report["images_registered"] == VIEWS and report["not_registered"] == []
    est = read_poses(out / "transforms.json")
    assert sorted(est) == sorted(truth)
    names = sorted(truth)
    errors = pose_errors(np.stack([est[k] for k in names]), np.stack([truth[k] for k in names]))
    assert errors["rotation_error_deg"]["mean"] < 0.5, errors
    assert errors["centre_error_of_radius_pct"]["mean"] < 1.0, errors
    assert report["mean_reprojection_error_px"] < 1.0


def test_scene_layout_and_report(processed) -> None:
    out, report = processed
    assert sorted(p.name for p in out.iterdir()) == ["images", "points.ply", "process.json", "sparse", "transforms.json"]
    assert not list(out.parent.glob(".scene.*")), "temporary folders left beside --out"
    data = json.loads((out / "transforms.json").read_text())
    for key in ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2", "camera_angle_x"):
        assert key in data, key
    assert data["w"] == data["h"] == RES
    aabb = data["aabb_scale"]
    assert aabb >= 1 and aabb & (aabb - 1) == 0
    centres = np.array([f["transform_matrix"] for f in data["frames"]])[:, :3, 3]
    assert np.linalg.norm(centres, axis=-1).mean() == pytest.approx(4.0)  # colmap2nerf's scale
    assert json.loads((out / "process.json").read_text())["images_registered"] == VIEWS
    assert set(report["seconds"]) >= {"images", "features", "matching", "background", "mapping", "write", "total"}
    # a moving camera before a still scene: no still background to drop, one model that passes the checks
    assert not report["static_background"]["removed"]
    assert report["static_background"]["images_with_static_keypoints"] < VIEWS // 2
    assert not report["quality"]["degenerate"] and len(report["quality"]["images"]) == VIEWS
    assert {f.name for f in (out / "sparse" / "0").iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}


def test_point_cloud_is_coloured_and_in_the_scene_frame(processed) -> None:
    import trimesh

    out, report = processed
    cloud = trimesh.load(out / "points.ply")
    assert len(cloud.vertices) == report["points3D"] > 100
    assert cloud.colors.shape[1] == 4 and cloud.colors[:, :3].std() > 10
    # The synthetic scene lies within radius ~1.3 of the origin inside a backdrop of radius 6,
    # and the cameras are at distance 4 from what they look at: points sit within the backdrop.
    assert np.percentile(np.linalg.norm(cloud.vertices, axis=-1), 50) < 8.0


def test_processed_scene_loads_and_data_info_reads_it(processed, capsys) -> None:
    out, _ = processed
    scene = load_scene(out)
    assert len(scene) == VIEWS and scene.cameras.c2w.shape == (VIEWS, 4, 4)
    assert main(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "instant-ngp" in text
    assert f"poses       {VIEWS} of {VIEWS} images registered" in text and str(out / "process.json") in text


def test_colmap_action_rewrites_the_same_scene(processed, tmp_path, capsys) -> None:
    out, _ = processed
    again = tmp_path / "again"
    again.mkdir()
    (again / "old.txt").write_text("replaced only with --force")
    args = ["process", "colmap", str(out / "sparse" / "0"), str(out / "images"), "--out", str(again)]
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err and (again / "old.txt").is_file()
    assert main(args + ["--force", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["images_registered"] == VIEWS and not (again / "old.txt").exists()
    a = json.loads((out / "transforms.json").read_text())
    b = json.loads((again / "transforms.json").read_text())
    assert [f["file_path"] for f in a["frames"]] == [f["file_path"] for f in b["frames"]]
    np.testing.assert_allclose(
        [f["transform_matrix"] for f in a["frames"]], [f["transform_matrix"] for f in b["frames"]], atol=1e-9
    )
    assert a["aabb_scale"] == b["aabb_scale"]
