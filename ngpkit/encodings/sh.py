"""Real spherical harmonics of bands 0..degree-1 (degree**2 values), the direction encoding of
Instant-NGP ("degree 4" = bands 0..3 = 16 values).

Orthonormal on the unit sphere (integral of Y_i Y_j over the sphere = delta_ij) with the
sign convention of tiny-cuda-nn (Condon-Shortley phase, bands ordered m = -l..l).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ngpkit.errors import NgpError

_PI = math.pi
C0 = 0.5 * math.sqrt(1 / _PI)
C1 = math.sqrt(3 / (4 * _PI))
C2_XY = 0.5 * math.sqrt(15 / _PI)  # xy, yz, xz
C2_Z = 0.25 * math.sqrt(5 / _PI)  # 3z^2 - 1
C2_XX = 0.25 * math.sqrt(15 / _PI)  # x^2 - y^2
C3_A = 0.25 * math.sqrt(35 / (2 * _PI))  # y(3x^2 - y^2), x(x^2 - 3y^2)
C3_B = 0.5 * math.sqrt(105 / _PI)  # xyz
C3_C = 0.25 * math.sqrt(21 / (2 * _PI))  # y(5z^2 - 1), x(5z^2 - 1)
C3_D = 0.25 * math.sqrt(7 / _PI)  # z(5z^2 - 3)
C3_E = 0.25 * math.sqrt(105 / _PI)  # z(x^2 - y^2)

MAX_DEGREE = 4


def sh_encode(dirs: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Unit directions (..., 3) -> real SH values (..., degree**2), degree in 1..4."""
    if not 1 <= degree <= MAX_DEGREE:
        raise NgpError(f"sh_encode: degree must lie in 1..{MAX_DEGREE}, got {degree}")
    if dirs.shape[-1] != 3:
        raise NgpError(f"sh_encode: directions must end in dimension 3, got {tuple(dirs.shape)}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree > 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            C2_XY * x * y,
            -C2_XY * y * z,
            C2_Z * (3 * zz - 1),
            -C2_XY * x * z,
            C2_XX * (xx - yy),
        ]
    if degree > 3:
        out += [
            -C3_A * y * (3 * xx - yy),
            C3_B * x * y * z,
            -C3_C * y * (5 * zz - 1),
            C3_D * z * (5 * zz - 3),
            -C3_C * x * (5 * zz - 1),
            C3_E * z * (xx - yy),
            -C3_A * x * (xx - 3 * yy),
        ]
    return torch.stack(out, -1)


class SHEncoding(nn.Module):
    """Directions (..., 3), unit length -> (..., degree**2) spherical-harmonic features."""

    def __init__(self, degree: int = 4) -> None:
        super().__init__()
        if not 1 <= degree <= MAX_DEGREE:
            raise NgpError(f"SHEncoding: degree must lie in 1..{MAX_DEGREE}, got {degree}")
        self.degree = degree

    @property
    def output_dim(self) -> int:
        return self.degree**2

    def forward(self, dirs: torch.Tensor) -> torch.Tensor:
        return sh_encode(dirs, self.degree)

    def extra_repr(self) -> str:
        return f"degree={self.degree}"
