"""Multiresolution grid encodings (Instant-NGP): hashed, or dense at every level for comparison."""

from __future__ import annotations

import torch
from torch import nn

from ngpkit.errors import NgpError
from ngpkit.ops.hashgrid import HashGridMeta, hash_encode, new_table

INIT_RANGE = 1e-4  # table init U(-1e-4, 1e-4), as in the paper


class HashGridEncoding(nn.Module):
    """Points in [0, 1]^dim (clamped) -> (..., n_levels * n_features) features.

    kind="hash": levels whose dense grid fits in 2^log2_T entries are dense, the rest hashed;
    kind="dense": every level is a dense grid (the paper's multiresolution dense baseline).
    The conventions (vertex placement, clamping, corner order) are documented in ngpkit.ops.hashgrid.
    """

    def __init__(
        self,
        dim: int = 3,
        n_levels: int = 16,
        n_features: int = 2,
        log2_T: int = 19,
        n_min: int = 16,
        n_max: int = 2048,
        kind: str = "hash",
    ) -> None:
        super().__init__()
        self.meta = HashGridMeta.create(dim, n_levels, n_features, log2_T, n_min, n_max, kind)
        self.n_min = n_min
        self.n_max = n_max
        self.table = nn.Parameter(new_table(self.meta))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        with torch.no_grad():
            self.table.uniform_(-INIT_RANGE, INIT_RANGE)

    @property
    def dim(self) -> int:
        return self.meta.dim

    @property
    def output_dim(self) -> int:
        return self.meta.output_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.meta.dim:
            raise NgpError(f"{type(self).__name__}: points must end in dimension {self.meta.dim}, got {tuple(x.shape)}")
        lead = x.shape[:-1]
        out = hash_encode(x.reshape(-1, self.meta.dim), self.table, self.meta)
        return out.reshape(*lead, self.output_dim)

    def extra_repr(self) -> str:
        m = self.meta
        return (
            f"dim={m.dim}, kind={m.kind}, levels={m.n_levels}, features={m.n_features}, log2_T={m.log2_T}, "
            f"resolutions={m.resolutions[0]}..{m.resolutions[-1]}, dense_levels={sum(m.dense)}, "
            f"entries={m.total_entries}"
        )


class DenseGridEncoding(HashGridEncoding):
    """Multiresolution dense grid: every level stores all (N_l + 1)^dim vertices, no hashing."""

    def __init__(
        self,
        dim: int = 3,
        n_levels: int = 8,
        n_features: int = 2,
        n_min: int = 16,
        n_max: int = 128,
    ) -> None:
        super().__init__(dim, n_levels, n_features, log2_T=30, n_min=n_min, n_max=n_max, kind="dense")
