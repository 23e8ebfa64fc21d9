"""SDF fitting: marching cubes on analytic fields, sphere tracing, metrics, a short fit, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from ngpkit.cli import main
from ngpkit.errors import NgpError
from ngpkit.meshes.compare import chamfer_distance, mesh_report
from ngpkit.meshes.marching import extract_mesh, marching_cubes, sample_grid, write_mesh
from ngpkit.meshes.sdf import MeshSDF
from ngpkit.render.sphere_trace import sphere_trace
from ngpkit.runio import load_checkpoint
from ngpkit.tasks import build_config, get_method
from ngpkit.tasks.sdf import SdfTask, iou, sample_training_points
from ngpkit.train import Trainer


def sphere_field(centre=(0.5, 0.5, 0.5), radius=0.3):
    c = torch.tensor(centre)
    return lambda p: (p - c).norm(dim=-1) - radius


# --- marching cubes -------------------------------------------------------------------------------


def test_marching_cubes_sphere_is_watertight_with_the_right_radius():
    r = 0.3
    mesh = extract_mesh(sphere_field(radius=r), resolution=48, chunk=5000)  # several chunks
    report = mesh_report(mesh)
    assert report["watertight"] and report["components"] == 1
    radii = np.linalg.norm(mesh.vertices - 0.5, axis=1)
    spacing = 1 / 47
    assert abs(radii.mean() - r) < 0.05 * spacing
    assert radii.max() - radii.min() < spacing
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * r**3, rel=0.01)  # positive: outward normals


def test_sample_grid_layout_and_chunking():
    f = lambda p: p[:, 0] + 10 * p[:, 1] + 100 * p[:, 2]  # noqa: E731
    grid = sample_grid(f, 5, chunk=7)
    t = np.linspace(0, 1, 5)
    assert grid[2, 0, 0] == pytest.approx(t[2])
    assert grid[0, 3, 0] == pytest.approx(10 * t[3])
    assert grid[1, 2, 4] == pytest.approx(t[1] + 10 * t[2] + 100 * t[4])


def test_padding_closes_a_surface_cut_by_the_box():
    cut = sphere_field(radius=0.6)  # pokes out of [0, 1]^3 on every side
    open_mesh = extract_mesh(cut, resolution=32)
    assert not open_mesh.is_watertight
    closed = extract_mesh(cut, resolution=32, pad_value=1.0)
    assert closed.is_watertight and len(closed.split(only_watertight=False)) == 1


def test_marching_cubes_needs_a_crossing():
    with pytest.raises(NgpError, match="never crosses"):
        marching_cubes(np.ones((4, 4, 4), dtype=np.float32))


def test_write_mesh_ply_and_obj(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    for name in ("m.ply", "m.obj"):
        path = write_mesh(tmp_path / name, mesh)
        back = trimesh.load(path, force="mesh")
        assert len(back.faces) == len(mesh.faces) and back.is_watertight
    with pytest.raises(NgpError, match="m.stl"):
        write_mesh(tmp_path / "m.stl", mesh)
    assert not list(tmp_path.glob(".*tmp"))


# --- tracing and metrics --------------------------------------------------------------------------


def test_sphere_trace_hits_an_analytic_sphere():
    origins = torch.tensor([[0.5, 0.5, -1.0], [0.5 + 0.2, 0.5, -1.0], [0.95, 0.95, -1.0]])
    dirs = torch.tensor([[0.0, 0.0, 1.0]] * 3)
    t_near, t_far = torch.full((3,), 1.0), torch.full((3,), 2.0)
    t, hit = sphere_trace(sphere_field(radius=0.3), origins, dirs, t_near, t_far, torch.ones(3, dtype=torch.bool))
    assert hit.tolist() == [True, True, False]
    expected = torch.tensor([1.5 - 0.3, 1.5 - math.sqrt(0.3**2 - 0.2**2)])
    assert torch.allclose(t[:2], expected, atol=1e-3)


def test_iou_hand_case():
    a = torch.tensor([True, True, False, False])
    b = torch.tensor([True, False, True, False])
    assert iou(a, b) == pytest.approx(1 / 3)
    assert iou(torch.zeros(3, dtype=torch.bool), torch.zeros(3, dtype=torch.bool)) == 1.0


def test_chamfer_of_spheres():
    gt_mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.3).apply_translation((0.5, 0.5, 0.5))
    gt = MeshSDF(gt_mesh.vertices, gt_mesh.faces)
    assert chamfer_distance(gt_mesh, gt, samples=20000) < 1e-6
    bigger = trimesh.creation.icosphere(subdivisions=4, radius=0.32).apply_translation((0.5, 0.5, 0.5))
    assert chamfer_distance(bigger, gt, samples=20000) == pytest.approx(2 * 0.02, rel=0.05)


def test_training_points_mix():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3).apply_translation((0.5, 0.5, 0.5))
    gt = MeshSDF(mesh.vertices, mesh.faces)
    pts = sample_training_points(gt, 8000, 0.25, (0.01, 0.001), torch.Generator().manual_seed(0))
    assert pts.shape == (8000, 3) and float(pts.min()) >= 0 and float(pts.max()) <= 1
    d = gt(pts).abs()
    uniform, near_a, near_b = d[:2000], d[2000:5000], d[5000:]
    assert float(near_b.median()) < 0.002 < float(near_a.median()) < 0.02 < float(uniform.median())


# --- fitting --------------------------------------------------------------------------------------

TINY = {"n_levels": 6, "log2_T": 14, "n_min": 8, "n_max": 64, "hidden": 32, "batch": 4096, "eval.points": 8192,
        "precision": "fp32"}
TINY_ARGS = ["--model.n-levels", "6", "--log2-T", "14", "--model.n-min", "8", "--model.n-max", "64",
             "--sampler.batch", "4096", "--model.precision", "fp32", "--no-progress"]


def sphere_mesh_file(tmp_path):
    path = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=1.0).export(path)
    return path


def test_fit_raises_iou(tmp_path):
    gt, norm = MeshSDF.from_file(sphere_mesh_file(tmp_path))
    config = build_config(get_method("sdf"), overrides={**TINY, "loop.steps": 40, "loop.val_every": 0,
                                                        "loop.progress": False, "loop.tensorboard": False})
    task = SdfTask(config, gt, norm)
    start = task.validate(0, None)
    summary = Trainer(task, config.loop, config.optim, tmp_path / "run").fit()
    assert summary["iou"] > 0.8 and summary["iou"] > start["iou"] + 0.1
    assert summary["iou_near_surface"] > 0.8
    assert summary["mae_near_surface"] < start["mae_near_surface"]


def test_cli_fit_eval_render_mesh(tmp_path, capsys):
    src = sphere_mesh_file(tmp_path)
    run = tmp_path / "run"
    argv = ["sdf", "fit", str(src), "--out", str(run), "--steps", "30", *TINY_ARGS, "--eval.mesh-resolution", "32"]
    assert main(argv) == 0
    final = json.loads((run / "metrics.json").read_text())["final"]
    assert final["iou"] > 0.8 and final["iou_near_surface"] > 0.6
    assert final["watertight"] and final["components"] >= 1 and final["chamfer"] < 0.05  # 30 steps: floaters remain
    config = json.loads((run / "config.json").read_text())
    frame = json.loads((run / "frame.json").read_text())
    assert config["method"] == "sdf" and frame["normalization"]["scale"] == pytest.approx(0.9 / 2, rel=1e-3)
    exported = trimesh.load(run / "mesh.ply", force="mesh")
    assert np.abs(np.linalg.norm(exported.vertices, axis=1).mean() - 1.0) < 0.15  # input-mesh coordinates

    capsys.readouterr()
    assert main(["sdf", "eval", str(run), "--json", "--points", "20000", "--res", "32"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["iou"] > 0.8 and result["iou_near_surface"] > 0.6 and result["chamfer"] < 0.05
    assert result["iou"] == pytest.approx(final["iou"], abs=0.02)  # fresh points, the same field

    png = tmp_path / "render.png"
    assert main(["sdf", "render", str(run), "--out", str(png), "--res", "48"]) == 0
    image = np.asarray(Image.open(png))
    assert image.shape == (48, 48, 3)
    assert (image[24, 24] < 250).any() and (image[0, 0] == 255).all()  # object in the middle, white corner

    obj = tmp_path / "surface.obj"
    assert main(["sdf", "mesh", str(run), "--out", str(obj), "--res", "24", "--unit"]) == 0
    unit = trimesh.load(obj, force="mesh")
    assert unit.vertices.min() >= -0.05 and unit.vertices.max() <= 1.05


def test_cli_mesh_errors(tmp_path, capsys):
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    assert main(["sdf", "fit", str(empty), "--out", str(tmp_path / "r"), "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "empty.obj" in err and err.count("\n") == 1
    assert main(["sdf", "render", str(tmp_path / "norun"), "--out", str(tmp_path / "x.png")]) == 2


def test_sdf_fit_resumes_exactly(tmp_path):
    src = sphere_mesh_file(tmp_path)
    common = [*TINY_ARGS, "--eval.mesh-resolution", "0", "--val-every", "0", "--optim.decay-final", "1.0"]
    assert main(["sdf", "fit", str(src), "--out", str(tmp_path / "a"), "--steps", "20", *common]) == 0
    assert main(["sdf", "fit", str(src), "--out", str(tmp_path / "b"), "--steps", "10", *common]) == 0
    assert main(["train", "--resume", str(tmp_path / "b"), "--steps", "20", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert a["step"] == b["step"] == 20
    for key, value in a["task"]["field"].items():
        assert torch.equal(value, b["task"]["field"][key]), key
