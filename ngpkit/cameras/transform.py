"""The similarity transform from a dataset's world frame into the frame a method works in."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Normalization:
    """How the dataset's world coordinates were mapped into the scene frame:
    x' = scale * rotation @ x + offset (camera axes rotate with the world).

    Stored in every run so that eval and render on another copy of the scene line up. The
    rotation is the identity except for readers that recentre the scene (LLFF, for NDC).
    """

    scale: float = 1.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def apply_to_c2w(self, c2w: torch.Tensor) -> torch.Tensor:
        out = c2w.clone()
        rot = torch.tensor(self.rotation, dtype=out.dtype)
        out[..., :3, :4] = rot @ c2w[..., :3, :4]
        out[..., :3, 3] = out[..., :3, 3] * self.scale + torch.tensor(self.offset, dtype=out.dtype)
        return out

    def c2w_to_world(self, c2w: np.ndarray) -> np.ndarray:
        """Inverse of `apply_to_c2w`: method-frame poses (..., 4, 4) back to the dataset's frame."""
        rot = np.asarray(self.rotation, dtype=np.float64)
        out = np.array(c2w, dtype=np.float64)
        out[..., :3, :3] = rot.T @ out[..., :3, :3]
        out[..., :3, 3] = ((out[..., :3, 3] - np.asarray(self.offset)) / self.scale) @ rot  # R^T (x - t) / s
        return out

    def points_to_world(self, points: np.ndarray) -> np.ndarray:
        """Method-frame points (..., 3) back to the dataset's frame."""
        inv = np.linalg.inv(self.matrix().numpy())
        return np.asarray(points, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]

    def matrix(self) -> torch.Tensor:
        """(4, 4) float64 affine map of points: [scale * rotation | offset]."""
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = torch.tensor(self.rotation, dtype=torch.float64) * self.scale
        m[:3, 3] = torch.tensor(self.offset, dtype=torch.float64)
        return m

    def then(self, other: Normalization) -> Normalization:
        """The normalization that applies `self` first, then `other`."""
        r1 = torch.tensor(self.rotation, dtype=torch.float64)
        r2 = torch.tensor(other.rotation, dtype=torch.float64)
        offset = other.scale * (r2 @ torch.tensor(self.offset, dtype=torch.float64)) + torch.tensor(other.offset, dtype=torch.float64)
        return Normalization(
            scale=float(self.scale * other.scale),
            offset=tuple(float(v) for v in offset),
            rotation=tuple(tuple(float(v) for v in row) for row in (r2 @ r1).tolist()),
        )

    def to_dict(self) -> dict:
        return {
            "scale": float(self.scale),
            "offset": [float(v) for v in self.offset],
            "rotation": [[float(v) for v in row] for row in self.rotation],
        }

    @staticmethod
    def from_dict(d: dict) -> Normalization:
        norm = Normalization(scale=float(d["scale"]), offset=tuple(float(v) for v in d["offset"]))
        if "rotation" in d:
            norm.rotation = tuple(tuple(float(v) for v in row) for row in d["rotation"])
        return norm
