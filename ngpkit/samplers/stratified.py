"""Stratified sampling along rays (NeRF, Mildenhall et al. 2020, eq. 2).

[near, far] is split into N equal bins; with ``perturb`` one sample is drawn uniformly in each
bin, t_i ~ U[t_n + (i-1)/N (t_f - t_n), t_n + i/N (t_f - t_n)], otherwise the bin midpoints
are used. With ``lindisp`` the bin edges are spaced evenly in disparity 1/t instead of depth
(the original code's option for scenes without a far bound); samples are still uniform in t
within each bin. Samples are sorted along each ray by construction.
"""

from __future__ import annotations

import torch


def bin_edges(near: torch.Tensor, far: torch.Tensor, n_bins: int, lindisp: bool = False) -> torch.Tensor:
    """Edges of ``n_bins`` bins per ray: (R,), (R,) -> (R, n_bins + 1), first = near, last = far."""
    u = torch.linspace(0.0, 1.0, n_bins + 1, device=near.device, dtype=near.dtype)
    near, far = near[:, None], far[:, None]
    if lindisp:
        edges = 1.0 / (1.0 / near * (1.0 - u) + 1.0 / far * u)
    else:
        edges = near + (far - near) * u
    # pin the ends exactly (1 / (1 / x) need not round-trip)
    edges[:, 0], edges[:, -1] = near[:, 0], far[:, 0]
    return edges


def stratified_samples(
    near: torch.Tensor,
    far: torch.Tensor,
    n_samples: int,
    perturb: bool,
    generator: torch.Generator | None = None,
    lindisp: bool = False,
) -> torch.Tensor:
    """Sample depths (R, n_samples), one per bin; uniform within the bin if ``perturb`` else the midpoint."""
    if near.ndim != 1 or far.shape != near.shape:
        raise ValueError(f"stratified_samples: near and far must both be (R,), got {tuple(near.shape)}, {tuple(far.shape)}")
    if n_samples < 1:
        raise ValueError(f"stratified_samples: n_samples must be >= 1, got {n_samples}")
    if lindisp and bool((near <= 0).any()):
        raise ValueError("stratified_samples: lindisp needs near > 0")
    edges = bin_edges(near, far, n_samples, lindisp)
    lower, upper = edges[:, :-1], edges[:, 1:]
    if perturb:
        u = torch.rand(lower.shape, generator=generator, device=near.device, dtype=near.dtype)
    else:
        u = torch.full_like(lower, 0.5)
    return lower + (upper - lower) * u
