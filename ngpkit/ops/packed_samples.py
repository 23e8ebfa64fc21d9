"""Packed samples: the samples of R rays in one flat list, ray after ray (nerfacc's layout), as
samplers emit them and the packed renderer and compositing read them (`ngpkit.volume`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class PackedSamples:
    """Samples of R rays, packed: samples of ray r are ray_indices == r, at [t0, t1], ordered along the ray."""

    ray_indices: torch.Tensor  # (S,) int64, sorted
    t0: torch.Tensor  # (S,)
    t1: torch.Tensor  # (S,)
    packed_info: torch.Tensor  # (R, 2) int64: (start, count)

    @property
    def n_rays(self) -> int:
        return int(self.packed_info.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.t0.shape[0])

    @property
    def deltas(self) -> torch.Tensor:
        return self.t1 - self.t0

    @property
    def t_mids(self) -> torch.Tensor:
        return (self.t0 + self.t1) * 0.5

    def select(self, keep: torch.Tensor) -> PackedSamples:
        """The samples where `keep` (bool [S]) is set, or at the increasing positions `keep`
        (int64 [K]), still packed and ordered; every ray stays (with fewer or no samples). Callers
        that pick from other per-sample tensors too pass the positions (`keep.nonzero()` once,
        then `index_select`: a boolean index finds the positions again each time)."""
        if keep.dtype == torch.bool:
            keep = keep.nonzero().squeeze(1)
        ray_indices = self.ray_indices.index_select(0, keep)
        counts = torch.bincount(ray_indices, minlength=self.n_rays)
        packed_info = torch.stack([torch.cumsum(counts, 0) - counts, counts], dim=1)
        return PackedSamples(ray_indices, self.t0.index_select(0, keep), self.t1.index_select(0, keep), packed_info)

    def to(self, device: torch.device | str) -> PackedSamples:
        return PackedSamples(*(t.to(device) for t in (self.ray_indices, self.t0, self.t1, self.packed_info)))
