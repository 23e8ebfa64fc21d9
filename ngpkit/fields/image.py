"""Image field (Instant-NGP §5.1, gigapixel image): 2D coordinates in [0, 1]^2 -> colour.

A 2D multiresolution hash grid (L levels × F features) followed by a bias-free ReLU MLP
(2 hidden layers of 64 by default) with a linear output, as the paper's image experiments.
Coordinates: u = x / W to the right, v = y / H downwards, pixel (i, j) centred at
((i + 0.5) / W, (j + 0.5) / H).
"""

from __future__ import annotations

import torch
from torch import nn

from ngpkit.encodings.hashgrid import HashGridEncoding
from ngpkit.fields.ngp import MLP


class ImageField(nn.Module):
    """uv (N, 2) in [0, 1]^2 -> values (N, out_dim) (linear output: unclipped colour)."""

    def __init__(
        self,
        out_dim: int = 3,
        n_levels: int = 16,
        n_features: int = 2,
        log2_T: int = 22,
        n_min: int = 16,
        n_max: int = 1024,
        hidden: int = 64,
        n_hidden: int = 2,
        precision: str = "fp32",
    ) -> None:
        super().__init__()
        self.encoding = HashGridEncoding(dim=2, n_levels=n_levels, n_features=n_features, log2_T=log2_T,
                                         n_min=n_min, n_max=n_max, kind="hash")
        self.mlp = MLP(self.encoding.output_dim, hidden, n_hidden, out_dim)
        self.mlp.precision = precision

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.encoding(uv)).float()
