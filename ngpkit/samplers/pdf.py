"""Hierarchical (coarse -> fine) sampling by inverting the piecewise-constant PDF of the coarse
weights (NeRF, Mildenhall et al. 2020, section 5.2), with the numerics of the original code:
1e-5 is added to every weight, the bins of the fine pass are the midpoints between coarse samples
(so the first and last coarse weights are dropped), deterministic sampling uses
u = linspace(0, 1, N) and the fine samples carry no gradient.
"""

from __future__ import annotations

import torch

from ngpkit.ops.pdf import invert_cdf_torch


def sample_pdf(
    bins: torch.Tensor,
    weights: torch.Tensor,
    n_samples: int,
    deterministic: bool,
    generator: torch.Generator | None = None,
    weight_eps: float = 1e-5,
    u: torch.Tensor | None = None,
) -> torch.Tensor:
    """Draw (R, n_samples) sorted samples from the PDF that is constant on each bin.

    bins: (R, M + 1) increasing edges; weights: (R, M) non-negative mass per bin (need not sum
    to 1). Samples are u -> CDF^-1(u) with the CDF linear inside each bin; u are sorted uniform
    draws, or linspace(0, 1, n_samples) when ``deterministic`` (exact quantiles), or the given
    sorted `u` (R, n_samples) (e.g. stratified draws).
    """
    if bins.ndim != 2 or weights.ndim != 2 or bins.shape[0] != weights.shape[0] or bins.shape[1] != weights.shape[1] + 1:
        raise ValueError(f"sample_pdf: need bins (R, M+1) and weights (R, M), got {tuple(bins.shape)}, {tuple(weights.shape)}")
    if n_samples < 1:
        raise ValueError(f"sample_pdf: n_samples must be >= 1, got {n_samples}")
    bins, weights = bins.detach(), weights.detach()
    n_rays = weights.shape[0]
    if u is not None:
        u = u.to(device=bins.device, dtype=bins.dtype).expand(n_rays, n_samples)
    elif deterministic:
        u = torch.linspace(0.0, 1.0, n_samples, device=bins.device, dtype=bins.dtype).expand(n_rays, n_samples)
    else:
        u = torch.rand(n_rays, n_samples, generator=generator, device=bins.device, dtype=bins.dtype)
        u = torch.sort(u, dim=-1).values
    return invert_cdf_torch(bins, weights, u, weight_eps)


def hierarchical_samples(
    t_coarse: torch.Tensor,
    weights_coarse: torch.Tensor,
    n_fine: int,
    deterministic: bool,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Coarse samples (R, Nc) + ``n_fine`` importance samples -> all depths sorted (R, Nc + n_fine).

    The PDF lives on the Nc - 2 intervals between consecutive coarse-sample midpoints, each
    weighted by the coarse weight of the sample inside it (the first and last weights are
    dropped), as in the original code.
    """
    if t_coarse.shape != weights_coarse.shape or t_coarse.ndim != 2 or t_coarse.shape[1] < 3:
        raise ValueError(
            f"hierarchical_samples: need t_coarse and weights_coarse (R, Nc >= 3) of the same shape, "
            f"got {tuple(t_coarse.shape)}, {tuple(weights_coarse.shape)}"
        )
    t_coarse = t_coarse.detach()
    mids = 0.5 * (t_coarse[:, 1:] + t_coarse[:, :-1])  # (R, Nc - 1) edges of Nc - 2 bins
    t_fine = sample_pdf(mids, weights_coarse[:, 1:-1], n_fine, deterministic, generator)
    return torch.sort(torch.cat([t_coarse, t_fine], dim=-1), dim=-1).values
