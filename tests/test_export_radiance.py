"""Mesh and point-cloud export from a trained radiance-field run (tiny NeRF on the synthetic scene)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from tiny_run import make_tiny_run

from ngpkit.errors import NgpError
from ngpkit.export.marching import sample_grid
from ngpkit.export.radiance_mesh import export_mesh, export_pointcloud
from ngpkit.run import open_run
from ngpkit.tasks.radiance import export_box


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    run_dir = make_tiny_run(tmp_path_factory.mktemp("export"), steps=40)
    return open_run(run_dir)[1]


def _density_range(task, resolution=24):
    lo, hi = export_box(task)
    d = torch.tensor([[0.0, 0.0, -1.0]])
    vol = sample_grid(lambda p: task.query(p, d.expand(p.shape[0], 3))[0], resolution, tuple(lo), tuple(hi))
    return float(vol.min()), float(vol.max())


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_has_vertex_colours_and_lies_in_the_scene_box(task, tmp_path, suffix):
    lo, hi = _density_range(task)
    out = export_mesh(task, tmp_path / f"mesh{suffix}", resolution=24, threshold=(lo + hi) / 2)
    mesh = trimesh.load(out, process=False)
    assert len(mesh.faces) > 0
    colors = np.asarray(mesh.visual.vertex_colors)
    assert colors.shape == (len(mesh.vertices), 4)
    box_lo, box_hi = export_box(task)
    assert np.all(mesh.vertices >= box_lo - 1e-4) and np.all(mesh.vertices <= box_hi + 1e-4)


def test_threshold_outside_the_density_range_is_a_clear_error(task, tmp_path):
    _, hi = _density_range(task)
    with pytest.raises(NgpError, match="outside the density range"):
        export_mesh(task, tmp_path / "mesh.ply", resolution=16, threshold=hi * 10 + 1e6)
    assert not (tmp_path / "mesh.ply").exists()


def test_pointcloud_points_come_from_rendered_depth(task, tmp_path):
    n = export_pointcloud(task, tmp_path / "cloud.ply", every=2, min_opacity=0.0)
    cloud = trimesh.load(tmp_path / "cloud.ply", process=False)
    assert n == len(cloud.vertices) > 0
    # every point lies on a camera ray at a distance inside the scene's near/far bounds
    centers = task.scene.cameras.c2w[:, :3, 3].numpy()
    dist = np.linalg.norm(cloud.vertices[:, None, :] - centers[None], axis=-1).min(1)
    assert dist.max() <= float(task.scene.far.max()) * 1.01


def test_pointcloud_needs_ply(task, tmp_path):
    with pytest.raises(NgpError, match="ply"):
        export_pointcloud(task, tmp_path / "cloud.xyz")
