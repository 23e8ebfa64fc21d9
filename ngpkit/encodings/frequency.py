"""NeRF positional (frequency) encoding, Mildenhall et al. 2020, eq. 4.

    gamma(p) = (p, sin(2^0 s p), cos(2^0 s p), ..., sin(2^(L-1) s p), cos(2^(L-1) s p))

with s = pi as written in the paper (docs/design.md, "NeRF"). The original NeRF code omits pi
(s = 1) and feeds raw world coordinates; pass ``scale=1.0`` to reproduce that. With s = pi the
lowest band has period 2, so inputs are expected roughly in [-1, 1] (the task normalises points).

Output layout (same as the original code): ``[p, sin(f0 p), cos(f0 p), sin(f1 p), cos(f1 p), ...]``
where each term is an ``in_dim`` block, i.e. for in_dim = 3 the features are
``x y z | sin(f0 x) sin(f0 y) sin(f0 z) | cos(f0 x) cos(f0 y) cos(f0 z) | ...``.
``n_freqs = 0`` with ``include_input=True`` is the identity (the "no PE" ablation).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class FrequencyEncoding(nn.Module):
    """Sinusoidal encoding of each input coordinate at octave frequencies 2^k * scale, k < n_freqs."""

    def __init__(self, in_dim: int, n_freqs: int, include_input: bool = True, scale: float = math.pi) -> None:
        super().__init__()
        if in_dim < 1:
            raise ValueError(f"FrequencyEncoding: in_dim must be >= 1, got {in_dim}")
        if n_freqs < 0:
            raise ValueError(f"FrequencyEncoding: n_freqs must be >= 0, got {n_freqs}")
        if n_freqs == 0 and not include_input:
            raise ValueError("FrequencyEncoding: n_freqs = 0 without include_input has no outputs")
        self.in_dim = in_dim
        self.n_freqs = n_freqs
        self.include_input = include_input
        self.scale = float(scale)
        # 2^k, k = 0..L-1: exact in any float dtype; the scale is applied as a Python float so that
        # float64 inputs get a float64 pi (a buffer follows .to(device) and is not trained)
        self.register_buffer("octaves", 2.0 ** torch.arange(n_freqs, dtype=torch.float32), persistent=False)

    @property
    def output_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.n_freqs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., in_dim) -> (..., output_dim)."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"FrequencyEncoding: expected last dim {self.in_dim}, got shape {tuple(x.shape)}")
        parts = [x] if self.include_input else []
        if self.n_freqs > 0:
            # (..., L, in_dim): row k is 2^k s x
            scaled = (x[..., None, :] * self.scale) * self.octaves.to(x.dtype)[:, None]
            # interleave per frequency: (..., L, 2, in_dim) -> (..., L * 2 * in_dim)
            sc = torch.stack([torch.sin(scaled), torch.cos(scaled)], dim=-2)
            parts.append(sc.reshape(*x.shape[:-1], 2 * self.n_freqs * self.in_dim))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, n_freqs={self.n_freqs}, include_input={self.include_input}, scale={self.scale:g}"
