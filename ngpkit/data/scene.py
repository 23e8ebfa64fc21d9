"""The in-memory scene type that every method consumes.

Images stay uint8 (H, W, 3 or 4) until a batch needs them, so a 200-view 800x800 scene costs
about 0.5 GB. Cameras are camera-to-world in the OpenGL convention (x right, y up, looking
along -z); see DESIGN.md section 3.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

# Camera models, stored per view as small integers so that kernels can switch on them.
PINHOLE = 0
OPENCV = 1  # radial-tangential: k1 k2 p1 p2 k3
OPENCV_FISHEYE = 2  # equidistant: k1 k2 k3 k4
MODEL_NAMES = {PINHOLE: "pinhole", OPENCV: "opencv", OPENCV_FISHEYE: "opencv_fisheye"}
# Order of the distortion coefficients in Cameras.dist; fisheye uses k1 k2 k3 k4.
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4")


@dataclass
class Cameras:
    """A batch of N cameras. All tensors are float32 on the CPU except width/height/model (int64)."""

    c2w: torch.Tensor  # (N, 4, 4) camera-to-world, OpenGL axes
    fx: torch.Tensor  # (N,)
    fy: torch.Tensor  # (N,)
    cx: torch.Tensor  # (N,)
    cy: torch.Tensor  # (N,)
    width: torch.Tensor  # (N,) int64
    height: torch.Tensor  # (N,) int64
    model: torch.Tensor  # (N,) int64, one of PINHOLE, OPENCV, OPENCV_FISHEYE
    dist: torch.Tensor  # (N, 6) k1 k2 p1 p2 k3 k4 (zeros where unused)

    def __len__(self) -> int:
        return int(self.c2w.shape[0])

    def __getitem__(self, index) -> "Cameras":
        """Subset by an int, slice, list or index tensor (always keeps the batch dimension)."""
        if isinstance(index, int):
            index = [index]
        return Cameras(**{name: getattr(self, name)[index] for name in self.__dataclass_fields__})

    def to(self, device: torch.device | str) -> "Cameras":
        return Cameras(**{name: getattr(self, name).to(device) for name in self.__dataclass_fields__})

    def scaled(self, factor: float) -> "Cameras":
        """Intrinsics for images resized by `factor` (e.g. 0.5 for a 2x downscale)."""
        return Cameras(
            c2w=self.c2w.clone(),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=self.cx * factor,
            cy=self.cy * factor,
            width=torch.round(self.width.double() * factor).long(),
            height=torch.round(self.height.double() * factor).long(),
            model=self.model.clone(),
            dist=self.dist.clone(),
        )

    @staticmethod
    def create(
        c2w,
        fx,
        fy,
        cx,
        cy,
        width,
        height,
        model=PINHOLE,
        dist=None,
    ) -> "Cameras":
        """Build from numpy/torch/scalars; scalars broadcast to every view."""
        c2w = torch.as_tensor(np.asarray(c2w), dtype=torch.float32)
        if c2w.ndim == 2:
            c2w = c2w[None]
        if c2w.shape[-2:] == (3, 4):
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(c2w.shape[0], 1, 4)
            c2w = torch.cat([c2w, bottom], dim=1)
        n = c2w.shape[0]

        def vec(value, dtype) -> torch.Tensor:
            t = torch.as_tensor(np.asarray(value), dtype=dtype)
            return t.expand(n).clone() if t.ndim == 0 else t.reshape(n).clone()

        if dist is None:
            dist_t = torch.zeros(n, 6)
        else:
            dist_t = torch.as_tensor(np.asarray(dist), dtype=torch.float32)
            dist_t = dist_t.expand(n, 6).clone() if dist_t.ndim == 1 else dist_t.reshape(n, 6).clone()
        return Cameras(
            c2w=c2w.contiguous(),
            fx=vec(fx, torch.float32),
            fy=vec(fy, torch.float32),
            cx=vec(cx, torch.float32),
            cy=vec(cy, torch.float32),
            width=vec(width, torch.int64),
            height=vec(height, torch.int64),
            model=vec(model, torch.int64),
            dist=dist_t,
        )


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

    def matrix(self) -> torch.Tensor:
        """(4, 4) float64 affine map of points: [scale * rotation | offset]."""
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = torch.tensor(self.rotation, dtype=torch.float64) * self.scale
        m[:3, 3] = torch.tensor(self.offset, dtype=torch.float64)
        return m

    def then(self, other: "Normalization") -> "Normalization":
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
    def from_dict(d: dict) -> "Normalization":
        norm = Normalization(scale=float(d["scale"]), offset=tuple(float(v) for v in d["offset"]))
        if "rotation" in d:
            norm.rotation = tuple(tuple(float(v) for v in row) for row in d["rotation"])
        return norm


@dataclass
class Scene:
    """Every view of a dataset with its camera, image, split and the scene bounds."""

    format: str  # "blender", "instant-ngp", "llff", "colmap"
    root: Path
    names: list[str]  # per view, e.g. "train/r_0"
    images: list[np.ndarray]  # per view, uint8 (H, W, 3) or (H, W, 4)
    cameras: Cameras
    splits: dict[str, np.ndarray]  # split name -> view indices (int64)
    aabb: np.ndarray  # (2, 3) [[min xyz], [max xyz]] in the scene frame
    near: np.ndarray  # (N,) per-view near bound
    far: np.ndarray  # (N,) per-view far bound
    forward_facing: bool = False  # LLFF-style captures (NeRF renders them in NDC)
    white_background: bool = False  # Blender convention: RGBA composited over white
    normalization: Normalization = field(default_factory=Normalization)
    depths: list[np.ndarray] | None = None  # optional ground-truth depth per view (float32, H x W)
    meta: dict = field(default_factory=dict)  # format-specific extras (aabb_scale, ...)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def has_alpha(self) -> bool:
        return any(img.shape[-1] == 4 for img in self.images)

    def split_indices(self, split: str) -> np.ndarray:
        if split not in self.splits:
            from ngpkit.errors import DatasetError

            raise DatasetError(f"{self.root}: no '{split}' split (have: {', '.join(sorted(self.splits)) or 'none'})")
        return self.splits[split]

    def image_float(self, index: int, background: tuple[float, float, float] | None = None) -> np.ndarray:
        """Image `index` as float32 RGB in [0, 1], composited over `background` (default: the
        scene's convention, white for Blender data, black otherwise) when it has alpha."""
        img = self.images[index].astype(np.float32) / 255.0
        if img.shape[-1] == 4:
            if background is None:
                background = (1.0, 1.0, 1.0) if self.white_background else (0.0, 0.0, 0.0)
            alpha = img[..., 3:4]
            img = img[..., :3] * alpha + np.asarray(background, np.float32) * (1.0 - alpha)
        return img

    def memory_bytes(self) -> int:
        return sum(img.nbytes for img in self.images)
