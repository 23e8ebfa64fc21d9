"""Signed-distance field (Instant-NGP §5.2): points in [0, 1]^3 -> signed distance (negative inside).

A 3D multiresolution hash grid followed by a bias-free ReLU MLP (2 hidden layers of 64) with one
linear output, as the paper's SDF experiments. Normals are the normalised finite-difference
gradient of the field (central differences), which needs no second-order kernel support.
"""

from __future__ import annotations

import torch
from torch import nn

from ngpkit.encodings.hashgrid import HashGridEncoding
from ngpkit.fields.ngp import MLP


class SdfField(nn.Module):
    """x (N, 3) in [0, 1]^3 -> sdf (N,) in the same units."""

    def __init__(
        self,
        n_levels: int = 16,
        n_features: int = 2,
        log2_T: int = 19,
        n_min: int = 16,
        n_max: int = 2048,
        hidden: int = 64,
        n_hidden: int = 2,
        precision: str = "fp32",
    ) -> None:
        super().__init__()
        self.encoding = HashGridEncoding(dim=3, n_levels=n_levels, n_features=n_features, log2_T=log2_T,
                                         n_min=n_min, n_max=n_max, kind="hash")
        self.mlp = MLP(self.encoding.output_dim, hidden, n_hidden, 1)
        self.mlp.precision = precision

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.encoding(x)).float()[:, 0]

    @torch.no_grad()
    def normals(self, x: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
        """Unit outward normals: central differences of the field with step eps along each axis."""
        offsets = torch.eye(3, dtype=x.dtype, device=x.device) * eps
        pts = torch.cat([x + offsets[k] for k in range(3)] + [x - offsets[k] for k in range(3)], dim=0)
        values = self.forward(pts).view(6, -1)
        grad = (values[:3] - values[3:]).t()
        return grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-12)
