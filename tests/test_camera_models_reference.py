"""ngpkit's lens models against COLMAP's own (pycolmap's Camera): the OpenCV radial-tangential
and the equidistant fisheye (OPENCV_FISHEYE) project camera points to the same pixels, and
ngpkit's rays through those pixels point back at them. COLMAP's pixel centres are at +0.5, as
ngpkit's, so pixels compare as they are."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
import torch

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, Cameras, pixel_directions_camera, project_points

W, H, FX, FY, CX, CY = 640, 480, 400.0, 410.0, 321.5, 238.25
CASES = {
    # ngpkit dist k1 k2 p1 p2 k3 k4; COLMAP's params after fx fy cx cy
    "opencv": (OPENCV, [-0.28, 0.09, 1.2e-3, -8e-4, 0.0, 0.0], "OPENCV", [-0.28, 0.09, 1.2e-3, -8e-4]),
    "fisheye": (OPENCV_FISHEYE, [0.05, -0.01, 0.0, 0.0, 0.004, -0.0007], "OPENCV_FISHEYE",
                [0.05, -0.01, 0.004, -0.0007]),
}


def camera_points(max_angle: float, n: int = 500) -> np.ndarray:
    """Points (OpenCV camera axes: y down, z forward) up to `max_angle` off the axis, depth 1..5."""
    rng = np.random.default_rng(0)
    angle, azim, depth = rng.uniform(0, max_angle, n), rng.uniform(0, 2 * np.pi, n), rng.uniform(1, 5, n)
    return np.stack([np.tan(angle) * np.cos(azim), np.tan(angle) * np.sin(azim), np.ones(n)], -1) * depth[:, None]


@pytest.mark.parametrize("name", list(CASES))
def test_projection_and_rays_match_colmap(name: str) -> None:
    model, dist, colmap_model, colmap_dist = CASES[name]
    ours = Cameras.create(np.eye(4), FX, FY, CX, CY, W, H, model=model, dist=dist)
    theirs = pycolmap.Camera(model=colmap_model, width=W, height=H, params=[FX, FY, CX, CY, *colmap_dist])
    points = camera_points(1.2 if name == "fisheye" else 0.6)
    expected = theirs.img_from_cam(points)
    world = torch.from_numpy(points * np.array([1.0, -1.0, -1.0]))  # OpenGL axes, camera at the origin
    px, py, depth = project_points(ours, 0, world)
    np.testing.assert_allclose(np.stack([px.numpy(), py.numpy()], -1), expected, atol=1e-6)
    np.testing.assert_allclose(depth.numpy(), points[:, 2], rtol=1e-12)
    # ngpkit's undistorted ray through COLMAP's pixel is COLMAP's camera ray (normalised coordinates)
    d = pixel_directions_camera(ours, 0, torch.from_numpy(expected[:, 0]), torch.from_numpy(expected[:, 1])).numpy()
    ray = np.stack([d[:, 0], -d[:, 1]], -1) / -d[:, 2:3]
    np.testing.assert_allclose(ray, theirs.cam_from_img(expected), atol=1e-7)
    np.testing.assert_allclose(ray, points[:, :2] / points[:, 2:], atol=1e-7)
