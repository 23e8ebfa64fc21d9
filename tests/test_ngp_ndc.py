"""Instant-NGP on forward-facing scenes with `sampler.ndc` marches NeRF's NDC mapped onto the unit cube: the marched
points are the NDC images of the world points, a known surface renders at its world distance,
and the colour sees the world directions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ngpkit.cameras.paths import pinhole_cameras
from ngpkit.data.scene import Scene
from ngpkit.tasks.ngp import NgpConfig, NgpTask
from ngpkit.tasks.ngp_grid import GridSamplerConfig


def forward_scene(n: int = 3, size: int = 16) -> Scene:
    """Cameras near the origin looking down -z (the LLFF frame after normalisation), near 1."""
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = np.linspace(-0.1, 0.1, n)
    cameras = pinhole_cameras(c2w, size, size, 20.0, 20.0)
    images = [np.zeros((size, size, 3), np.uint8)] * n
    return Scene(format="test", root=Path("ff"), names=[f"v{i}" for i in range(n)], images=images, cameras=cameras,
                 splits={"train": np.arange(n)}, aabb=np.array([[-2.0, -2.0, -20.0], [2.0, 2.0, -1.0]], np.float32),
                 near=np.full(n, 1.0), far=np.full(n, 20.0), kind="forward-facing", extent_scale=None)


def ndc_config() -> NgpConfig:
    config = NgpConfig(sampler=GridSamplerConfig())  # the grid's march in NDC (proposals share the depth conversion)
    config.rays.ndc = True
    return config


def test_marched_points_are_the_ndc_images_of_the_world_points():
    task = NgpTask(forward_scene(), ndc_config(), torch.device("cpu"))
    assert task.ndc and task.n_cascades == 1 and task.sampling.cone_angle == 0.0
    g = torch.Generator().manual_seed(0)
    origins = torch.randn(64, 3, generator=g) * 0.1
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    o, d, t_near, t_far, view_dirs = task.rays.march(origins, dirs)
    assert torch.equal(view_dirs, dirs)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(64))
    distance = torch.rand(64, generator=g) * 20 + 1.5  # world points beyond the near plane (z < -1)
    world = origins + distance[:, None] * dirs
    grid, seen = task.rays.grid_points(world)
    assert bool(seen.all())
    # the same point on the marched ray: its NDC parameter from the world distance
    length = task.rays.length(origins, dirs)
    t_n = -(1.0 + origins[:, 2]) / dirs[:, 2]
    oz = origins[:, 2] + t_n * dirs[:, 2]
    t_ndc = 1.0 - oz / (oz + (distance - t_n) * dirs[:, 2])  # inverse of ndc_to_distance
    torch.testing.assert_close(o + (t_ndc * length)[:, None] * d, grid, atol=1e-4, rtol=1e-4)
    assert bool((t_near == 0).all()) or bool((t_near >= 0).all())
    inside = (grid >= 0).all(-1) & (grid <= 1).all(-1)
    assert bool((t_far[inside] >= t_ndc[inside] * length[inside] - 1e-4).all())


def test_a_wall_renders_at_its_world_distance():
    config = ndc_config()
    config.sampler.render.fused = False  # the stand-in field below is the task's functions, which the fused rounds skip
    task = NgpTask(forward_scene(), config, torch.device("cpu"))
    wall_z = -6.0  # a plane at world z = -6 (grid z = 1 + 1 / z, so world z = 1 / (grid z - 1))

    def density(points):
        world_z = 1.0 / (points[:, 2] - 1.0).clamp(max=-1e-6)
        return torch.where((world_z - wall_z).abs() < 0.05, 1e4, 0.0)

    def field(points, dirs):
        rgb = (dirs * 0.5 + 0.5).clamp(0, 1)  # the colour shows which directions the field saw
        return density(points), rgb

    task._field_fn = field
    task._geometry_fn = lambda points: (density(points), torch.zeros(points.shape[0], 1))
    task._color_fn = lambda features, dirs: (dirs * 0.5 + 0.5).clamp(0, 1)
    task._color_by_ray_fn = lambda features, ray_dirs, ray_of: (ray_dirs.index_select(0, ray_of) * 0.5 + 0.5).clamp(0, 1)
    origins = torch.tensor([[0.0, 0.0, 0.0], [0.05, -0.02, 0.0]])
    dirs = torch.nn.functional.normalize(torch.tensor([[0.1, 0.05, -1.0], [-0.2, 0.1, -1.0]]), dim=-1)
    out = task.render_rays(origins, dirs, torch.ones(2), torch.full((2,), 20.0))
    torch.testing.assert_close(out.opacity, torch.ones(2), atol=1e-3, rtol=0)
    expected = (wall_z - origins[:, 2]) / dirs[:, 2]  # distance along the unit world ray to the plane
    torch.testing.assert_close(out.depth, expected, atol=0.08, rtol=0)
    torch.testing.assert_close(out.rgb, dirs * 0.5 + 0.5, atol=1e-3, rtol=0)


def test_points_before_the_near_plane_have_no_density():
    task = NgpTask(forward_scene(), ndc_config(), torch.device("cpu"))
    sigma, _ = task.query(torch.tensor([[0.0, 0.0, -0.5], [0.0, 0.0, -3.0]]), torch.tensor([[0.0, 0.0, -1.0]] * 2))
    assert float(sigma[0]) == 0.0


def test_every_training_view_lies_inside_the_ndc_cube():
    """Cameras beside the first see past the edges of its NDC image: the cube's x', y' extent
    grows to hold every training pixel from the near plane to infinity (the first camera's
    [-1, 1] alone cut black corners into held-out views)."""
    from ngpkit.cameras import all_pixel_rays

    scene = forward_scene(n=3)
    task = NgpTask(scene, ndc_config(), torch.device("cpu"))
    assert task.rays.extent[0] > task.rays.extent[1] >= 1.0  # the cameras lie along x: x' widens
    for view in range(3):
        origins, dirs = (a.reshape(-1, 3) for a in all_pixel_rays(scene.cameras, view))
        o, d = task.rays.cube_rays(origins, dirs)
        for end in (o, o + d):  # the near plane, infinity
            assert bool(((end >= 0) & (end <= 1)).all()), f"view {view} leaves the cube"
