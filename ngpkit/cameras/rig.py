"""`CameraRig`: a scene's training cameras and what camera paths and viewers need to know about
them, in the method's frame. The data layer builds it (`Scene.rig()`); nothing here needs images."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ngpkit.cameras.poses import OrbitBasis, mean_up
from ngpkit.cameras.transform import Normalization
from ngpkit.cameras.types import Cameras


@dataclass
class CameraRig:
    cameras: Cameras  # the training views
    near: np.ndarray  # (N,) near bound per training view
    far: np.ndarray  # (N,) far bound per training view
    center: np.ndarray  # (3,) the point the views look at (the scene centre)
    forward_facing: bool  # the views all look one way (LLFF): spirals, not orbits
    normalization: Normalization  # dataset frame -> this frame (camera-path files use the dataset's)

    def __len__(self) -> int:
        return len(self.cameras)

    def c2w(self) -> np.ndarray:
        """(N, 4, 4) float64 camera-to-world of the training views."""
        return self.cameras.c2w.double().numpy()

    def up(self) -> np.ndarray:
        return mean_up(self.c2w())

    def world_up(self) -> np.ndarray:
        """The mean up vector in the dataset's own frame."""
        rot = np.asarray(self.normalization.rotation, dtype=np.float64)
        up = rot.T @ self.up()
        return up / np.linalg.norm(up)

    def reference_size(self) -> tuple[int, int]:
        """(width, height) of the first training view."""
        return int(self.cameras.width[0]), int(self.cameras.height[0])

    def reference_fov_y(self) -> float:
        """Vertical field of view of the first training view, degrees."""
        return 2.0 * math.degrees(math.atan(0.5 * float(self.cameras.height[0]) / float(self.cameras.fy[0])))

    def focals(self, width: int, height: int) -> tuple[float, float]:
        """Focal lengths at width x height that keep the first view's horizontal field of view and pixel aspect."""
        fx = float(self.cameras.fx[0]) * width / float(self.cameras.width[0])
        return fx, fx * float(self.cameras.fy[0]) / float(self.cameras.fx[0])

    def orbit(self) -> OrbitBasis:
        """The orbit about the scene centre and the mean up vector, azimuth 0 at the first view."""
        return OrbitBasis.create(self.center, self.up(), self.c2w()[0, :3, 3])
