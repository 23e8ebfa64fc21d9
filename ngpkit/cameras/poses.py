"""Pose utilities: look-at, the average pose, the mean up vector, the point the cameras look at,
the LLFF focus depth, and the one orbit camera every viewer and path uses (`OrbitBasis`).

All poses are camera-to-world (4, 4) float64 numpy arrays in OpenGL axes (x right, y up, the
camera looks along -z); see docs/design.md, "Frames and conventions".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ngpkit.errors import NgpError

# A least-squares centre of attention needs the viewing axes to disagree: the smallest eigenvalue
# of mean(I - d d^T) is about sin^2 of the axes' spread; below this (about 14 degrees) the cameras
# look the same way (a forward-facing capture) and the "closest point to every axis" is unstable.
PARALLEL_AXES = 0.06


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def look_at(eye, target, up) -> np.ndarray:
    """OpenGL camera-to-world (4, 4) at `eye` looking at `target` with `up` roughly up.
    Raises ValueError when eye == target or the view direction is parallel to `up`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    if np.linalg.norm(back) < 1e-12:
        raise ValueError("position and look_at coincide")
    back = unit(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up), 1e-30):
        raise ValueError("the view direction is parallel to the up vector")
    right = unit(right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(back, right), back, eye
    return c2w


def average_pose(c2w: np.ndarray) -> np.ndarray:
    """The mean camera (LLFF's `poses_avg`): mean position, mean viewing axis, mean up."""
    c2w = np.asarray(c2w, dtype=np.float64)
    center = c2w[:, :3, 3].mean(0)
    back = unit(c2w[:, :3, 2].sum(0))
    up = c2w[:, :3, 1].sum(0)
    right = unit(np.cross(up, back))
    up = np.cross(back, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, up, back], 1)
    pose[:3, 3] = center
    return pose


def mean_up(c2w: np.ndarray) -> np.ndarray:
    """Unit mean of the cameras' up (y) axes."""
    up = np.asarray(c2w, dtype=np.float64)[:, :3, 1].sum(0)
    if np.linalg.norm(up) < 1e-9:
        raise NgpError("the cameras' up vectors cancel out; cannot choose an up direction")
    return unit(up)


def axes_disagreement(c2w: np.ndarray) -> float:
    """Smallest eigenvalue of mean(I - d d^T) over the viewing axes d: 0 when every camera looks
    the same way, about sin^2 of the axes' angular spread otherwise (2/3 for axes in all directions)."""
    axes = -np.asarray(c2w, dtype=np.float64)[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    return float(np.linalg.eigvalsh(proj.mean(0)).min())


def attention_center(c2w: np.ndarray) -> np.ndarray | None:
    """The least-squares point closest to every camera's optical axis, or None when the axes are
    nearly parallel (`axes_disagreement` below PARALLEL_AXES: a forward-facing capture)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if len(c2w) < 2 or axes_disagreement(c2w) < PARALLEL_AXES:
        return None
    origins, axes = c2w[:, :3, 3], -c2w[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # I - d d^T per camera
    return np.linalg.solve(proj.sum(0), (proj @ origins[:, :, None]).sum(0)[:, 0])


def focus_depth(near: np.ndarray, far: np.ndarray) -> float:
    """LLFF's focus distance: harmonic blend of 0.9 x the nearest and 5 x the farthest bound."""
    close, inf = float(np.min(near)) * 0.9, float(np.max(far)) * 5.0
    dt = 0.75
    return 1.0 / ((1.0 - dt) / close + dt / inf)


def _perpendicular(up: np.ndarray) -> np.ndarray:
    return unit(np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0]))


@dataclass(frozen=True)
class OrbitBasis:
    """Cameras on a sphere about `center`: azimuth about `up` from `e1` towards `e2`, elevation
    towards `up`, all looking at the centre. The one orbit camera of paths, viewers and SDF renders."""

    center: np.ndarray
    up: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    @staticmethod
    def create(center, up, toward=None) -> OrbitBasis:
        """Azimuth 0 lies towards `toward` (a point, e.g. the first camera) projected onto the
        plane normal to `up`; any perpendicular direction when it is None or on the axis."""
        center = np.asarray(center, dtype=np.float64)
        up = unit(np.asarray(up, dtype=np.float64))
        e1 = None
        if toward is not None:
            offset = np.asarray(toward, dtype=np.float64) - center
            flat = offset - (offset @ up) * up
            if np.linalg.norm(flat) > 1e-6 * max(np.linalg.norm(offset), 1e-12):
                e1 = unit(flat)
        e1 = _perpendicular(up) if e1 is None else e1
        return OrbitBasis(center, up, e1, np.cross(up, e1))

    def eye(self, azimuth_deg: float, elevation_deg: float, radius: float) -> np.ndarray:
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        ring = math.cos(az) * self.e1 + math.sin(az) * self.e2
        return self.center + radius * (math.cos(el) * ring + math.sin(el) * self.up)

    def pose(self, azimuth_deg: float, elevation_deg: float, radius: float) -> np.ndarray:
        """Camera-to-world (4, 4); elevation is kept within +-89 degrees (look-at degenerates at the pole)."""
        return look_at(self.eye(azimuth_deg, max(-89.0, min(89.0, elevation_deg)), radius), self.center, self.up)

    def spherical(self, point) -> tuple[float, float, float]:
        """(azimuth, elevation) in degrees and the distance of `point` from the centre."""
        offset = np.asarray(point, dtype=np.float64) - self.center
        radius = float(np.linalg.norm(offset))
        if radius < 1e-12:
            return 0.0, 0.0, 0.0
        elevation = math.degrees(math.asin(float(np.clip(offset @ self.up / radius, -1.0, 1.0))))
        azimuth = math.degrees(math.atan2(float(offset @ self.e2), float(offset @ self.e1)))
        return azimuth, elevation, radius
