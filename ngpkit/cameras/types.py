"""The `Cameras` type: a batch of cameras with intrinsics, lens model and pose.

Poses are camera-to-world in the OpenGL convention (x right, y up, the camera looks along -z);
intrinsics and distortion follow OpenCV (see docs/design.md, "Frames and conventions").
"""

from __future__ import annotations

from dataclasses import dataclass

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

    def __getitem__(self, index) -> Cameras:
        """Subset by an int, slice, list or index tensor (always keeps the batch dimension)."""
        if isinstance(index, int):
            index = [index]
        return Cameras(**{name: getattr(self, name)[index] for name in self.__dataclass_fields__})

    def to(self, device: torch.device | str) -> Cameras:
        return Cameras(**{name: getattr(self, name).to(device) for name in self.__dataclass_fields__})

    def scaled(self, factor: float) -> Cameras:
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
    ) -> Cameras:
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
