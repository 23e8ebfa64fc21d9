"""The browser's camera as ngpkit cameras, and back; every value a client sends is checked here.

viser reports a client's camera as `wxyz` (the rotation R in P_world = R p_camera + t, OpenCV axes:
+z forward, -y up), `position` (t), `fov` (vertical, radians) and the canvas size. ngpkit poses are
camera-to-world in OpenGL axes (-z forward, +y up), so c2w = [R diag(1, -1, -1) | t]. The viewer's
3D scene is the method's frame, so these cameras go to `task.render_camera` as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ngpkit.cameras import Cameras
from ngpkit.cameras.paths import pinhole_cameras

MIN_SIDE, MAX_SIDE = 16, 1024  # the longer side of a viewer frame, pixels
MAX_ASPECT = 16.0  # canvases wider (or taller) than 16:1 are refused
MAX_COORDINATE = 1e6  # |position| beyond this is refused (far outside any scene)
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0])


class ViewError(ValueError):
    """A camera or setting from a client that cannot be rendered; the message says why."""


@dataclass(frozen=True)
class View:
    """A validated client camera: pose in the method's frame, vertical fov, canvas aspect."""

    c2w: np.ndarray  # (4, 4) float64, OpenGL axes
    fov_y_deg: float
    aspect: float  # width / height

    def size(self, max_side: int) -> tuple[int, int]:
        """(width, height) with the canvas aspect and the longer side `max_side` (clamped to the caps)."""
        side = int(min(max(int(max_side), MIN_SIDE), MAX_SIDE))
        if self.aspect >= 1.0:
            return side, max(1, round(side / self.aspect))
        return max(1, round(side * self.aspect)), side

    def cameras(self, width: int, height: int) -> Cameras:
        """One pinhole camera of this view at width x height (square pixels, centred principal point)."""
        fy = 0.5 * height / math.tan(math.radians(self.fov_y_deg) / 2.0)
        return pinhole_cameras(self.c2w[None], width, height, fy, fy)


def _finite(values, n: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ViewError(f"camera {name} must be {n} numbers") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ViewError(f"camera {name} must be {n} finite numbers")
    return arr


def view_from_client(wxyz, position, fov_rad, width, height) -> View:
    """A `View` from a client's camera message, or ViewError naming the bad value."""
    q = _finite(wxyz, 4, "orientation")
    norm = float(np.linalg.norm(q))
    if norm < 1e-6:
        raise ViewError("camera orientation is not a rotation (zero quaternion)")
    t = _finite(position, 3, "position")
    if np.abs(t).max() > MAX_COORDINATE:
        raise ViewError(f"camera position beyond {MAX_COORDINATE:g}")
    fov = _finite([fov_rad], 1, "field of view")[0]
    if not math.radians(0.1) <= fov <= math.radians(170.0):
        raise ViewError("camera field of view must lie between 0.1 and 170 degrees")
    w, h = _finite([width, height], 2, "canvas size")
    if w < 1 or h < 1:
        raise ViewError("camera canvas size must be positive")
    aspect = w / h
    if not 1.0 / MAX_ASPECT <= aspect <= MAX_ASPECT:
        raise ViewError(f"camera canvas aspect must lie between 1:{MAX_ASPECT:g} and {MAX_ASPECT:g}:1")
    c2w = np.eye(4)
    c2w[:3, :3] = quaternion_matrix(q / norm) @ _GL_FROM_CV
    c2w[:3, 3] = t
    return View(c2w=c2w, fov_y_deg=math.degrees(fov), aspect=aspect)


def quaternion_matrix(wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = (float(v) for v in wxyz)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def viser_pose(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) in viser's convention of an OpenGL camera-to-world pose."""
    from scipy.spatial.transform import Rotation

    rot = np.asarray(c2w, dtype=np.float64)[:3, :3] @ _GL_FROM_CV
    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return np.array([w, x, y, z]), np.asarray(c2w, dtype=np.float64)[:3, 3].copy()
