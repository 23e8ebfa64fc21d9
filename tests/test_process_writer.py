"""The COLMAP -> instant-ngp conversion: intrinsics keys per camera model, colmap2nerf's frame
(mean up on +z, focus at the origin, mean camera distance 4), aabb_scale, and the similarity
alignment used to measure pose errors."""

from __future__ import annotations

import math

import numpy as np
import pycolmap
import pytest

from ngpkit.process.evaluate import pose_errors, umeyama
from ngpkit.process.writer import aabb_scale_for, camera_keys, ngp_frame


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def test_camera_keys_per_model() -> None:
    simple = camera_keys(pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 480))
    assert simple["fl_x"] == simple["fl_y"] == 500.0 and (simple["cx"], simple["cy"]) == (320.0, 240.0)
    assert simple["camera_angle_x"] == pytest.approx(2 * math.atan(320 / 500)) and simple["p1"] == 0.0
    opencv = pycolmap.Camera.create_from_model_name(2, "OPENCV", 400.0, 100, 80)
    opencv.params = [400.0, 410.0, 50.5, 40.5, 0.1, -0.02, 0.001, 0.002]
    keys = camera_keys(opencv)
    assert (keys["fl_y"], keys["k2"], keys["p2"], keys["w"], keys["h"]) == (410.0, -0.02, 0.002, 100, 80)
    fisheye = pycolmap.Camera.create_from_model_name(3, "OPENCV_FISHEYE", 300.0, 100, 100)
    fisheye.params = [300.0, 300.0, 50.0, 50.0, 0.1, 0.2, 0.3, 0.4]
    keys = camera_keys(fisheye)
    assert keys["is_fisheye"] is True and (keys["k3"], keys["k4"]) == (0.3, 0.4) and "p1" not in keys
    with pytest.raises(Exception, match="FOV is not supported"):
        camera_keys(pycolmap.Camera.create_from_model_name(4, "FOV", 300.0, 100, 100))


def test_ngp_frame_matches_colmap2nerf_conventions() -> None:
    """Cameras on a ring looking at a point: after conversion the mean up is +z, the focus is
    the origin, the mean distance is 4, and `world` maps COLMAP centres onto the new ones."""
    rng = np.random.default_rng(0)
    world_rot, focus = _rotation(rng), np.array([1.0, -2.0, 0.5])
    c2w_cv = np.tile(np.eye(4), (12, 1, 1))
    for k, a in enumerate(np.linspace(0, 2 * np.pi, 12, endpoint=False)):
        eye = focus + world_rot @ np.array([7 * np.cos(a), 7 * np.sin(a), 2.0])
        fwd = (focus - eye) / np.linalg.norm(focus - eye)  # OpenCV +z looks at the focus
        down = np.cross(fwd, world_rot @ np.array([-np.sin(a), np.cos(a), 0.0]))
        down -= fwd * (down @ fwd)
        down /= np.linalg.norm(down)
        c2w_cv[k, :3, :3] = np.stack([np.cross(down, fwd), down, fwd], axis=1)
        c2w_cv[k, :3, 3] = eye
    c2w, world = ngp_frame(c2w_cv)
    assert np.linalg.norm(c2w[:, :3, 3], axis=-1).mean() == pytest.approx(4.0)
    up = c2w[:, :3, 1].mean(axis=0)
    assert up / np.linalg.norm(up) == pytest.approx([0, 0, 1], abs=1e-9)
    looks = -c2w[:, :3, 2]  # OpenGL cameras look along -z: they all look at the origin
    to_origin = -c2w[:, :3, 3] / np.linalg.norm(c2w[:, :3, 3], axis=-1, keepdims=True)
    assert np.einsum("ij,ij->i", looks, to_origin) == pytest.approx(np.ones(12))
    mapped = c2w_cv[:, :3, 3] @ world[:3, :3].T + world[:3, 3]
    assert mapped == pytest.approx(c2w[:, :3, 3])
    assert np.linalg.det(world[:3, :3]) > 0


def test_aabb_scale_is_a_power_of_two_holding_the_points() -> None:
    rng = np.random.default_rng(0)
    assert aabb_scale_for(np.zeros((0, 3))) == 1
    assert aabb_scale_for(rng.uniform(-1.4, 1.4, (1000, 3))) == 1  # 0.66 * 1.4 < 1
    assert aabb_scale_for(rng.uniform(-5.0, 5.0, (1000, 3))) == 4  # 0.66 * 5 = 3.3
    points = np.concatenate([rng.uniform(-1, 1, (1000, 3)), [[1e6, 0, 0]]])  # one outlier
    assert aabb_scale_for(points) == 1
    assert aabb_scale_for(rng.uniform(-1e4, 1e4, (100, 3))) == 128


def test_umeyama_and_pose_errors_undo_a_similarity() -> None:
    rng = np.random.default_rng(1)
    ref = np.tile(np.eye(4), (8, 1, 1))
    for k in range(8):
        ref[k, :3, :3], ref[k, :3, 3] = _rotation(rng), rng.normal(size=3) * 3
    rot, scale, shift = _rotation(rng), 0.37, np.array([4.0, -1.0, 2.0])
    est = ref.copy()
    est[:, :3, :3] = rot @ ref[:, :3, :3]
    est[:, :3, 3] = scale * ref[:, :3, 3] @ rot.T + shift
    s, r, t = umeyama(est[:, :3, 3], ref[:, :3, 3])
    assert s == pytest.approx(1 / scale) and r == pytest.approx(rot.T, abs=1e-9)
    errors = pose_errors(est, ref)
    assert errors["rotation_error_deg"]["max"] < 1e-5 and errors["centre_error"]["max"] < 1e-9
    est[0, :3, :3] = est[0, :3, :3] @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # one view off by 90 deg
    assert pose_errors(est, ref)["rotation_error_deg"]["max"] == pytest.approx(90.0, abs=1e-6)
