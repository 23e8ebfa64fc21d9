"""`ngp export nerfstudio|colmap`: the run's scene written in nerfstudio's and COLMAP's formats and
read back by ngpkit's own readers gives the same views: poses in the dataset's frame (1e-5),
intrinsics and lens models, image count, splits and pixels; refined poses where the run refined
them; and options that would be ignored are refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from data_helpers import orbit_poses, pattern, write_png
from tiny_run import build_task, make_tiny_run

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, PINHOLE, Cameras, generate_rays
from ngpkit.cameras.refinement import PoseRefinement, corrected_c2w
from ngpkit.cli import main
from ngpkit.data import load_scene
from ngpkit.export.scene_formats import scene_export, write_colmap, write_nerfstudio
from ngpkit.runio import read_json

TOL = 1e-5


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """A tiny NeRF run on the synthetic scene (24 px, 8 views: train, val and test)."""
    return make_tiny_run(tmp_path_factory.mktemp("export_scene"), steps=4)


def dataset_poses(scene) -> np.ndarray:
    return scene.normalization.c2w_to_world(scene.cameras.c2w.double().numpy())


def flat(name: str) -> str:
    return name.replace("/", "_")


def kept(scene, i: int) -> np.ndarray:
    """View i's pixels used in training (all of them without a mask)."""
    mask = scene.mask(i)
    return np.ones(np.asarray(scene.images[i]).shape[:2], bool) if mask is None else mask


def assert_same_scene(original, back, name_of) -> None:
    """Every view of `original` is in `back` (under name_of(its name)) with the same pose in the
    dataset's frame, intrinsics, model, distortion, pixels, mask and split."""
    assert len(back) == len(original)
    index = {n: i for i, n in enumerate(back.names)}
    order = [index[name_of(n)] for n in original.names]
    np.testing.assert_allclose(dataset_poses(back)[order], dataset_poses(original), atol=TOL)
    for key in ("fx", "fy", "cx", "cy", "width", "height", "model", "dist"):
        np.testing.assert_allclose(getattr(back.cameras, key)[order].numpy(), getattr(original.cameras, key).numpy(),
                                   rtol=1e-6, atol=1e-7, err_msg=key)
    for i, j in enumerate(order):
        np.testing.assert_array_equal(np.asarray(back.images[j]), np.asarray(original.images[i]))
        if original.masks is not None:  # a view without a mask is written with one that keeps every pixel
            np.testing.assert_array_equal(kept(back, j), kept(original, i))
    return order


def test_nerfstudio_export_reads_back_as_the_run_saw_it(tiny, tmp_path, capsys):
    out = tmp_path / "ns"
    assert main(["export", "nerfstudio", str(tiny), "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"wrote nerfstudio data {out}: 8 views")
    written = json.loads((out / "transforms.json").read_text())
    assert written["camera_model"] == "PINHOLE" and "fl_x" in written and "applied_transform" not in written
    original = load_scene(read_json(tiny / "config.json")["config"]["data"]["path"])
    back = load_scene(out)
    assert back.format == "nerfstudio"
    assert_same_scene(original, back, lambda n: f"images/{flat(n)}")
    for split, idx in original.splits.items():  # the run's splits, by file
        assert sorted(back.names[i] for i in back.splits[split]) == sorted(f"images/{flat(original.names[i])}"
                                                                           for i in idx)


def test_colmap_export_reads_back_as_the_run_saw_it(tiny, tmp_path, capsys):
    out = tmp_path / "colmap"
    assert main(["export", "colmap", str(tiny), "--out", str(out), "--text"]) == 0
    assert (out / "sparse" / "0" / "images.txt").is_file() and (out / "images").is_dir()
    original = load_scene(read_json(tiny / "config.json")["config"]["data"]["path"])
    back = load_scene(out)
    assert back.format == "colmap" and back.meta["camera_models"] == ["PINHOLE"] and back.meta["points3D"] == 0
    assert_same_scene(original, back, flat)
    binary = tmp_path / "colmap_bin"
    assert main(["export", "colmap", str(tiny), "--out", str(binary)]) == 0
    assert (binary / "sparse" / "0" / "cameras.bin").is_file()
    np.testing.assert_allclose(dataset_poses(load_scene(binary)), dataset_poses(back), atol=TOL)


def test_points_from_the_field_and_refusals(tiny, tmp_path, capsys):
    out = tmp_path / "ns"
    assert main(["export", "nerfstudio", str(tiny), "--out", str(out), "--points-every", "2",
                 "--min-opacity", "0.0"]) == 0
    written = json.loads((out / "transforms.json").read_text())
    import trimesh

    cloud = trimesh.load(out / written["ply_file_path"])
    assert len(cloud.vertices) > 100 and np.abs(cloud.vertices).max() < 20  # around the scene (radius-4 cameras)
    cm = tmp_path / "cm"
    assert main(["export", "colmap", str(tiny), "--out", str(cm), "--points-every", "4", "--min-opacity", "0"]) == 0
    assert load_scene(cm).meta["points3D"] > 100
    capsys.readouterr()
    for args, message in (
        (["nerfstudio", str(tiny), "--out", str(tmp_path / "x"), "--min-opacity", "0.5"], "add --points-every"),
        (["nerfstudio", str(tiny), "--out", str(out)], "exists and is not empty; pass --force"),
        (["colmap", str(tiny), "--out", str(tiny)], "would replace the input"),
    ):
        assert main(["export", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("ngp: error: ") and "\n" not in err and message in err, err
    assert main(["export", "nerfstudio", str(tiny), "--out", str(out), "--force"]) == 0
    assert "ply_file_path" not in json.loads((out / "transforms.json").read_text())


HOLDER = """
import sys
from ngpkit import runlock
runlock.acquire(sys.argv[1], "ngp test")
print("held", flush=True)
sys.stdin.read()
"""


def test_an_out_inside_the_run_needs_its_lock(tiny, tmp_path, capsys):
    """Writing into the run takes its lock (refused while another process holds it); writing
    elsewhere only reads the run."""
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tiny)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        capsys.readouterr()
        assert main(["export", "colmap", str(tiny), "--out", str(tiny / "exports" / "colmap")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"pid {holder.pid}" in err, err
        assert not (tiny / "exports" / "colmap").exists()
        assert main(["export", "colmap", str(tiny), "--out", str(tmp_path / "colmap")]) == 0
    finally:
        holder.kill()
        holder.wait(timeout=30)
    assert main(["export", "colmap", str(tiny), "--out", str(tiny / "exports" / "colmap")]) == 0
    assert (tiny / "exports" / "colmap" / "sparse" / "0" / "images.bin").is_file()


def write_ns_scene(root: Path, models: list[tuple[str, dict]]) -> Path:
    """A nerfstudio scene with per-frame intrinsics: each frame (camera_model, distortion keys)."""
    poses = orbit_poses(len(models), seed=7)
    frames = []
    for i, (_, dist) in enumerate(models):
        w, h = 12 + 2 * (i % 2), 10
        write_png(root / f"images/f{i}.png", pattern(h, w, 3, i))
        frames.append({"file_path": f"images/f{i}.png", "transform_matrix": poses[i].tolist(), "w": w, "h": h,
                       "fl_x": 11.0 + i, "fl_y": 12.0 + i, "cx": w / 2 + 0.25 * i, "cy": 5.0 - 0.1 * i, **dist})
    (root / "transforms.json").write_text(json.dumps({"camera_model": models[0][0], "frames": frames}))
    return root


@pytest.mark.parametrize("model, dist, expected", [
    ("OPENCV", {"k1": -0.1, "k2": 0.02, "p1": 1e-3, "p2": -2e-3, "k3": 0.004}, OPENCV),  # FULL_OPENCV in COLMAP
    ("OPENCV", {"k1": -0.1, "k2": 0.02, "p1": 1e-3, "p2": -2e-3}, OPENCV),
    ("OPENCV_FISHEYE", {"k1": 0.05, "k2": -0.01, "k3": 0.004, "k4": -0.0007}, OPENCV_FISHEYE),
    ("PINHOLE", {}, PINHOLE),
])
def test_per_view_intrinsics_and_lens_models_round_trip(tmp_path, model, dist, expected):
    data = write_ns_scene(tmp_path / "data", [(model, dist if i != 1 else {**dist, "k1": 0.0}) for i in range(5)])
    task, _ = build_task("ngp", data)
    export = scene_export(task)
    original = load_scene(data)
    assert original.cameras.model[0] == expected
    write_nerfstudio(export, tmp_path / "ns")
    write_colmap(export, tmp_path / "colmap")
    frames = json.loads((tmp_path / "ns" / "transforms.json").read_text())["frames"]
    assert all("fl_x" in f for f in frames)  # per-frame intrinsics, as they differ
    assert_same_scene(original, load_scene(tmp_path / "ns"), lambda n: f"images/{flat(n)}")
    assert_same_scene(original, load_scene(tmp_path / "colmap"), flat)


def test_mixed_models_are_refused_for_nerfstudio_only(tmp_path):
    from ngpkit.errors import NgpError

    data = write_ns_scene(tmp_path / "data", [("OPENCV", {})] * 3)
    task, _ = build_task("ngp", data)
    task.scene.cameras.model[1] = OPENCV_FISHEYE
    with pytest.raises(NgpError, match="mix camera models .*use ngp export colmap"):
        write_nerfstudio(scene_export(task), tmp_path / "ns")
    write_colmap(scene_export(task), tmp_path / "colmap")
    assert load_scene(tmp_path / "colmap").cameras.model.tolist() == [PINHOLE, OPENCV_FISHEYE, PINHOLE]


def test_masks_are_exported_with_their_views(tmp_path):
    data = write_ns_scene(tmp_path / "data", [("OPENCV", {})] * 3)
    mask = np.full((10, 14), 255, np.uint8)
    mask[:4] = 0
    write_png(data / "masks" / "f1.png", mask)
    meta = json.loads((data / "transforms.json").read_text())
    meta["frames"][1]["mask_path"] = "masks/f1.png"
    (data / "transforms.json").write_text(json.dumps(meta))
    task, _ = build_task("ngp", data)
    export = scene_export(task)
    write_nerfstudio(export, tmp_path / "ns")
    write_colmap(export, tmp_path / "colmap")
    original = load_scene(data)
    for back, name_of in ((load_scene(tmp_path / "ns"), lambda n: f"images/{flat(n)}"),
                          (load_scene(tmp_path / "colmap"), flat)):
        order = assert_same_scene(original, back, name_of)
        assert back.mask(order[1])[:4].sum() == 0 and back.mask(order[1])[4:].all()
        assert kept(back, order[0]).all()


def test_refined_poses_are_exported_for_the_training_views(tmp_path):
    """With pose refinement the training views' poses are the corrected ones (their rays are the
    rays the run trained with, in the dataset's frame); held-out views keep theirs."""
    data = write_ns_scene(tmp_path / "data", [("PINHOLE", {})] * 9)
    task, _ = build_task("ngp", data, pose_refine=True)
    train = task.scene.train_indices()
    with torch.no_grad():
        task.pose_refinement.delta.copy_(torch.randn(len(train), 6, generator=torch.Generator().manual_seed(0)) * 0.05)
    export = scene_export(task)
    assert export.refined
    given = dataset_poses(task.scene)
    held = np.setdiff1d(np.arange(9), train)
    np.testing.assert_allclose(export.c2w[held], given[held], atol=TOL)
    assert np.abs(export.c2w[train] - given[train]).max() > 1e-3
    # the rays of the exported cameras are the corrected training rays, mapped to the dataset frame
    cams = task.scene.cameras
    view = torch.as_tensor(np.repeat(train, 4))
    px, py = torch.rand(len(view)) * 12, torch.rand(len(view)) * 10
    o, d = generate_rays(cams, view, px, py)
    o, d = task.pose_refinement(view, o, d)
    norm = task.scene.normalization
    exported = Cameras.create(export.c2w, cams.fx, cams.fy, cams.cx, cams.cy, cams.width, cams.height)
    o2, d2 = generate_rays(exported, view, px.double(), py.double())
    np.testing.assert_allclose(o2.numpy(), norm.points_to_world(o.detach().double().numpy()), atol=TOL)
    rot = np.asarray(norm.rotation)
    np.testing.assert_allclose(d2.numpy(), d.detach().double().numpy() @ rot, atol=TOL)


def test_corrected_c2w_matches_the_corrected_rays():
    c2w = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    c2w[:, :3, 3] = torch.randn(4, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    refine = PoseRefinement(torch.tensor([0, 2, 3]))
    with torch.no_grad():
        refine.delta.copy_(torch.randn(3, 6, generator=torch.Generator().manual_seed(2)) * 0.1)
    cams = Cameras.create(c2w.numpy(), 10.0, 10.0, 5.0, 5.0, 10, 10)
    view, px, py = torch.tensor([0, 1, 2, 3, 2]), torch.rand(5) * 10, torch.rand(5) * 10
    o, d = refine(view, *generate_rays(cams, view, px, py))
    fixed = Cameras.create(corrected_c2w(c2w, torch.tensor([0, 2, 3]), refine.delta).numpy(), 10.0, 10.0, 5.0, 5.0,
                           10, 10)
    o2, d2 = generate_rays(fixed, view, px, py)
    torch.testing.assert_close(o2, o.detach(), atol=1e-6, rtol=0)
    torch.testing.assert_close(d2, d.detach(), atol=1e-6, rtol=0)
    assert torch.equal(corrected_c2w(c2w, torch.tensor([0, 2, 3]), refine.delta)[1], c2w[1])
