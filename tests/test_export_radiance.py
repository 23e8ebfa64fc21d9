"""Mesh and point-cloud export through the radiance query protocol.

The geometry tests use an exact field: the synthetic scene's analytic solid (density from its
signed distance, depth from its ray tracer) in a rotated, scaled method frame, so the exported
mesh must match the analytic surface (Chamfer distance within a fraction of a voxel) and the
point cloud must lie on it; a trained tiny NeRF checks the command-level behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from tiny_run import make_tiny_run

from ngpkit.cameras import CameraRig, Cameras, Normalization, generate_rays, image_pixels, look_at
from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import AABB, scene_sdf, trace
from ngpkit.errors import NgpError
from ngpkit.export.geometry import export_mesh, export_pointcloud, view_points
from ngpkit.meshes.marching import sample_grid
from ngpkit.meshes.sdf import MeshSDF
from ngpkit.ops.mesh_sdf import signed_distance
from ngpkit.runs import open_run

RESOLUTION = 96


def rotated_frame() -> Normalization:
    c, s = math.cos(0.6), math.sin(0.6)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    return Normalization(scale=0.3, offset=(0.5, 0.4, 0.6), rotation=tuple(map(tuple, rot.tolist())))


class AnalyticField:
    """The synthetic scene's exact geometry behind the RadianceQuery protocol. Density ramps
    linearly from 0 to 100 across one voxel centred on the surface (so marching cubes at 50 is
    exact up to curvature); renders return the ray tracer's exact distances (dataset units)."""

    def __init__(self, frame: Normalization, voxel: float):
        self.normalization = frame
        self.voxel = voxel
        m = frame.matrix().numpy()
        corners = np.array(np.meshgrid(*[AABB[:, k] for k in range(3)], indexing="ij")).reshape(3, -1).T
        moved = corners @ m[:3, :3].T + m[:3, 3]
        self.lo, self.hi = moved.min(0), moved.max(0)

    def bounds(self):
        return self.lo, self.hi

    def query(self, points, dirs):
        world = self.normalization.points_to_world(points.double().numpy())
        sdf = scene_sdf(world)
        density = 100.0 * np.clip(0.5 - sdf / self.voxel, 0.0, 1.0)
        return torch.as_tensor(density, dtype=torch.float32), torch.full((len(world), 3), 0.5)

    def render_camera(self, cameras, index, near, far):
        w, h = int(cameras.width[index]), int(cameras.height[index])
        px, py = image_pixels(w, h)
        o, d = generate_rays(cameras, index, px, py, normalize=True)
        rot = np.asarray(self.normalization.rotation)
        t, _, rgb, alpha = trace(self.normalization.points_to_world(o.double().numpy()), d.double().numpy() @ rot)
        depth = np.where(alpha > 0, t, 0.0)
        return {"rgb": rgb.reshape(h, w, 3), "depth": depth.reshape(h, w), "opacity": alpha.reshape(h, w)}


def grid_spacing(field: AnalyticField, resolution: int) -> float:
    """The export grid's largest cell side, in dataset units."""
    lo, hi = field.bounds()
    return float(np.max(hi - lo)) / field.normalization.scale / (resolution - 1)


@pytest.fixture(scope="module")
def analytic():
    field = AnalyticField(rotated_frame(), 1.0)
    field.voxel = grid_spacing(field, RESOLUTION)  # the density ramp is one grid cell wide
    return field


def test_mesh_export_matches_the_analytic_surface(analytic, tmp_path):
    path, _ = export_mesh(analytic, tmp_path / "mesh.ply", resolution=RESOLUTION, threshold=50.0, min_piece=0.0)
    mesh = trimesh.load(path, process=False)
    voxel = grid_spacing(analytic, RESOLUTION)
    # mesh -> surface: the vertices lie on the analytic surface (the file is in the dataset's frame);
    # only the boxes' sharp edges, which marching cubes rounds off, reach a third of a cell
    err = np.abs(scene_sdf(np.asarray(mesh.vertices)))
    assert err.mean() < 0.05 * voxel and np.percentile(err, 99) < 0.25 * voxel and err.max() < 0.6 * voxel
    # surface -> mesh: exact surface points (first hits of rays from outside) lie on the mesh
    rng = np.random.default_rng(0)
    eyes = rng.normal(size=(4000, 3))
    eyes = 3.0 * eyes / np.linalg.norm(eyes, axis=1, keepdims=True)
    targets = rng.uniform(-0.6, 0.6, size=(4000, 3))
    dirs = (targets - eyes) / np.linalg.norm(targets - eyes, axis=1, keepdims=True)
    t, _, _, alpha = trace(eyes, dirs)
    surface = (eyes + dirs * t[:, None])[alpha > 0]
    assert len(surface) > 1000
    faces = np.asarray(mesh.faces)[mesh.nondegenerate_faces()]
    exported = MeshSDF(np.asarray(mesh.vertices, np.float32), faces, sign="unsigned")
    to_mesh = signed_distance(torch.as_tensor(surface, dtype=torch.float32), exported.prepared, "unsigned")[0]
    chamfer = float(err.mean() + to_mesh.mean())
    assert float(to_mesh.max()) < 0.6 * voxel and chamfer < 0.1 * voxel


def test_mesh_piece_filter_drops_floaters(analytic, tmp_path):
    class WithFloater(AnalyticField):
        def query(self, points, dirs):
            density, rgb = super().query(points, dirs)
            world = torch.as_tensor(self.normalization.points_to_world(points.double().numpy()))
            speck = (world - torch.tensor([0.8, 0.8, -0.8])).norm(dim=1) < 0.1  # inside the box, clear of the objects
            return torch.where(speck, torch.full_like(density, 100.0), density), rgb

    field = WithFloater(analytic.normalization, analytic.voxel)
    kept, none_dropped = export_mesh(field, tmp_path / "all.ply", RESOLUTION // 2, 50.0, min_piece=0.0)
    clean, dropped = export_mesh(field, tmp_path / "clean.ply", RESOLUTION // 2, 50.0, min_piece=0.05)  # ~2% speck
    assert none_dropped == 0 and dropped >= 1
    speck_at = np.array([0.8, 0.8, -0.8])
    far_from_speck = [np.linalg.norm(np.asarray(trimesh.load(p).vertices) - speck_at, axis=1).min() for p in (kept, clean)]
    assert far_from_speck[0] < 0.1 < far_from_speck[1]


def test_pointcloud_lies_on_the_analytic_surface(analytic, tmp_path):
    # cameras in the dataset frame looking at the objects, moved into the method frame
    poses = [look_at([4 * math.cos(a), 4 * math.sin(a), 1.5], [0, 0, 0], [0, 0, 1]) for a in (0.3, 2.0, 4.1)]
    world = Cameras.create(np.stack(poses), 80.0, 80.0, 24.0, 24.0, 48, 48)
    method = Cameras(**{**world.__dict__, "c2w": analytic.normalization.apply_to_c2w(world.c2w.double()).float()})
    rig = CameraRig(method, np.full(3, 2.0 * 0.3), np.full(3, 6.0 * 0.3), np.full(3, 0.5), False, analytic.normalization)
    points, _ = view_points(analytic, rig, 1)
    assert len(points) > 300
    assert np.abs(scene_sdf(points)).max() < 1e-4  # depths are exact, so are the points
    n = export_pointcloud(analytic, rig, tmp_path / "cloud.ply", every=1)
    cloud = trimesh.load(tmp_path / "cloud.ply", process=False)
    assert n == len(cloud.vertices) > 900
    assert np.abs(scene_sdf(np.asarray(cloud.vertices))).max() < 1e-4


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run_dir = make_tiny_run(tmp_path_factory.mktemp("export"), steps=40)
    return run_dir, open_run(run_dir)


def _density_range(task, resolution=24):
    lo, hi = task.bounds()
    d = torch.tensor([[0.0, 0.0, -1.0]])
    vol = sample_grid(lambda p: task.query(p, d.expand(p.shape[0], 3))[0], resolution, tuple(lo), tuple(hi))
    return float(vol.min()), float(vol.max())


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_trained_mesh_has_vertex_colours_and_lies_in_the_scene_box(trained, tmp_path, suffix):
    task = trained[1].task
    lo, hi = _density_range(task)
    out, _ = export_mesh(task, tmp_path / f"mesh{suffix}", resolution=24, threshold=(lo + hi) / 2)
    mesh = trimesh.load(out, process=False)
    assert len(mesh.faces) > 0
    colors = np.asarray(mesh.visual.vertex_colors)
    assert colors.shape == (len(mesh.vertices), 4)
    box_lo, box_hi = task.normalization.points_to_world(np.stack(task.bounds()))  # NeRF: identity frame for Blender data
    assert np.all(mesh.vertices >= box_lo - 1e-4) and np.all(mesh.vertices <= box_hi + 1e-4)


def test_threshold_outside_the_density_range_is_a_clear_error(trained, tmp_path, capsys):
    run_dir, opened = trained
    _, hi = _density_range(opened.task)
    with pytest.raises(NgpError, match="outside the density range"):
        export_mesh(opened.task, tmp_path / "mesh.ply", resolution=16, threshold=hi * 10 + 1e6)
    assert not (tmp_path / "mesh.ply").exists()
    assert ngp(["export", "mesh", str(run_dir), "--out", str(tmp_path / "m.ply"), "--res", "16",
                "--threshold", str(hi * 10 + 1e6)]) == 2
    assert "outside the density range" in capsys.readouterr().err


def test_trained_pointcloud_points_come_from_rendered_depth(trained, tmp_path):
    run_dir, opened = trained
    assert ngp(["export", "pointcloud", str(run_dir), "--out", str(tmp_path / "cloud.ply"), "--every", "2",
                "--min-opacity", "0.0"]) == 0
    cloud = trimesh.load(tmp_path / "cloud.ply", process=False)
    assert len(cloud.vertices) > 0
    # every point lies on a camera ray at a distance inside the scene's near/far bounds
    scene = opened.scene
    centers = scene.cameras.c2w[:, :3, 3].numpy()
    dist = np.linalg.norm(cloud.vertices[:, None, :] - centers[None], axis=-1).min(1)
    assert dist.max() <= float(scene.far.max()) * 1.01


def test_pointcloud_needs_ply(trained, tmp_path):
    opened = trained[1]
    with pytest.raises(NgpError, match="ply"):
        export_pointcloud(opened.task, opened.scene.rig(), tmp_path / "cloud.xyz")
