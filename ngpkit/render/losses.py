"""Regularisers over packed samples.

The distortion loss of mip-NeRF 360 (Barron et al. 2022, eq. 15) pulls each ray's weights
together into as few, as short intervals as possible; it is what removes the semi-transparent
fog a sparse forward-facing capture otherwise settles into (and with it, most samples per ray).
For one ray with weights w_i on intervals [t0_i, t1_i] with midpoints m_i and lengths d_i:

    L = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i

computed in O(samples) on sorted samples as 2 sum_i w_i (m_i W_<i - (w m)_<i) with exclusive
sums per ray (`ngpkit.ops.composite.exclusive_optical_depth`).
"""

from __future__ import annotations

import torch

from ngpkit.ops.composite import exclusive_optical_depth


def distortion_loss(weights: torch.Tensor, t_mids: torch.Tensor, deltas: torch.Tensor, ray_indices: torch.Tensor,
                    packed_info: torch.Tensor) -> torch.Tensor:
    """Per-ray distortion loss (n_rays,) of packed samples sorted by t within each ray."""
    n_rays = packed_info.shape[0]
    t_mids, deltas = t_mids.detach(), deltas.detach()
    below_w = exclusive_optical_depth(weights, ray_indices, packed_info)  # W_<i
    below_wm = exclusive_optical_depth(weights * t_mids, ray_indices, packed_info)  # (w m)_<i
    per_sample = 2.0 * weights * (t_mids * below_w - below_wm) + weights.square() * deltas / 3.0
    return weights.new_zeros(n_rays).index_add(0, ray_indices, per_sample)
