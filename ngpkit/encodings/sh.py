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


def sh_encode(dirs: torch.Tensor, degree: int = 4, out: torch.Tensor | None = None) -> torch.Tensor:
    """Unit directions (..., 3) -> real SH values (..., degree**2), degree in 1..4.

    `out` (N, degree**2), e.g. columns of a larger feature buffer, receives the values in place
    (directions (N, 3) without gradients): the same numbers as the differentiable expression below,
    without a fresh tensor per term and the final stack (which dominated the colour pass)."""
    if not 1 <= degree <= MAX_DEGREE:
        raise NgpError(f"sh_encode: degree must lie in 1..{MAX_DEGREE}, got {degree}")
    if dirs.shape[-1] != 3:
        raise NgpError(f"sh_encode: directions must end in dimension 3, got {tuple(dirs.shape)}")
    if out is not None:
        if dirs.dim() != 2 or out.shape != (dirs.shape[0], degree**2):
            raise NgpError(f"sh_encode: out must be ({dirs.shape[0]}, {degree**2}), got {tuple(out.shape)}")
        if dirs.requires_grad and torch.is_grad_enabled():
            raise NgpError("sh_encode: out= is for directions without gradients")
        return _sh_into(dirs, degree, out)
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


def _sh_into(dirs: torch.Tensor, degree: int, out: torch.Tensor) -> torch.Tensor:
    """sh_encode's terms, each written in place into a row of a contiguous (degree**2, N) block
    (scratch rows reused), then one transposing copy into `out`."""
    x, y, z = dirs.to(torch.float32).t().contiguous()
    rows = torch.empty(degree**2, dirs.shape[0], dtype=torch.float32, device=dirs.device)
    col = list(rows)
    col[0].fill_(C0)
    if degree > 1:
        torch.mul(y, -C1, out=col[1])
        torch.mul(z, C1, out=col[2])
        torch.mul(x, -C1, out=col[3])
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        tmp = torch.empty_like(x)
        torch.mul(torch.mul(x, y, out=tmp), C2_XY, out=col[4])
        torch.mul(torch.mul(y, z, out=tmp), -C2_XY, out=col[5])
        torch.mul(torch.sub(torch.mul(zz, 3, out=tmp), 1, out=tmp), C2_Z, out=col[6])
        torch.mul(torch.mul(x, z, out=tmp), -C2_XY, out=col[7])
        x2_y2 = xx - yy
        torch.mul(x2_y2, C2_XX, out=col[8])
    if degree > 3:
        torch.mul(torch.mul(torch.sub(torch.mul(xx, 3, out=tmp), yy, out=tmp), y, out=tmp), -C3_A, out=col[9])
        torch.mul(torch.mul(torch.mul(x, y, out=tmp), z, out=tmp), C3_B, out=col[10])
        five_zz_1 = torch.sub(torch.mul(zz, 5), 1)
        torch.mul(torch.mul(five_zz_1, y, out=tmp), -C3_C, out=col[11])
        torch.mul(torch.mul(torch.sub(torch.mul(zz, 5, out=tmp), 3, out=tmp), z, out=tmp), C3_D, out=col[12])
        torch.mul(torch.mul(five_zz_1, x, out=tmp), -C3_C, out=col[13])
        torch.mul(torch.mul(x2_y2, z, out=tmp), C3_E, out=col[14])
        torch.mul(torch.mul(torch.sub(xx, torch.mul(yy, 3, out=tmp), out=tmp), x, out=tmp), -C3_A, out=col[15])
    out.copy_(rows.t())
    return out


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
