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
    (directions (N, 3) without gradients): the differentiable expression's numbers bit for bit, in
    about half its time (no fresh tensor per term, no final stack)."""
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
    (scratch rows reused), then one transposing copy into `out`. Every term multiplies in the
    expression's order (constant, then the factors left to right), so the values are
    sh_encode's bit for bit."""
    x, y, z = dirs.t().contiguous()
    rows = torch.empty(degree**2, dirs.shape[0], dtype=dirs.dtype, device=dirs.device)
    col = list(rows)
    tmp, tmp2 = torch.empty_like(x), torch.empty_like(x)

    def product(constant: float, factors: tuple[torch.Tensor, ...], into: torch.Tensor) -> None:
        """into = constant * factors[0] * factors[1] * ..., left to right."""
        acc = torch.mul(factors[0], constant, out=tmp if len(factors) > 1 else into)
        for i, factor in enumerate(factors[1:], start=2):
            acc = torch.mul(acc, factor, out=into if i == len(factors) else tmp)

    col[0].fill_(C0)
    if degree > 1:
        product(-C1, (y,), col[1])
        product(C1, (z,), col[2])
        product(-C1, (x,), col[3])
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        product(C2_XY, (x, y), col[4])
        product(-C2_XY, (y, z), col[5])
        product(C2_Z, (torch.sub(torch.mul(zz, 3, out=tmp2), 1, out=tmp2),), col[6])
        product(-C2_XY, (x, z), col[7])
        x2_y2 = xx - yy
        product(C2_XX, (x2_y2,), col[8])
    if degree > 3:
        product(-C3_A, (y, torch.sub(torch.mul(xx, 3, out=tmp2), yy, out=tmp2)), col[9])
        product(C3_B, (x, y, z), col[10])
        five_zz_1 = torch.sub(torch.mul(zz, 5), 1)
        product(-C3_C, (y, five_zz_1), col[11])
        product(C3_D, (z, torch.sub(torch.mul(zz, 5, out=tmp2), 3, out=tmp2)), col[12])
        product(-C3_C, (x, five_zz_1), col[13])
        product(C3_E, (z, x2_y2), col[14])
        product(-C3_A, (x, torch.sub(xx, torch.mul(yy, 3, out=tmp2), out=tmp2)), col[15])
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
