"""Inverse-CDF sampling of piecewise-constant PDFs: the pure-PyTorch reference, and the native
kernel (`csrc/pdf.cpp`, the same math) for inference. No gradients: samples are positions, not a
loss's inputs.

The reference divides by the histogram's total as `torch.sum` rounds it in float32 (training's
numerics, `ngpkit.samplers.pdf.sample_pdf`) or, with `exact_total`, by the total rounded once, as
the kernel does. Training keeps the former: with the exact total a budgeted 1920x1080 capture run
ended several dB lower, for reasons not understood (docs/design.md, "Proposal sampling").
"""

from __future__ import annotations

import torch

from ngpkit.ops.backend import use_native


def invert_cdf_torch(bins: torch.Tensor, weights: torch.Tensor, u: torch.Tensor, weight_eps: float,
                     exact_total: bool = False) -> torch.Tensor:
    """(R, N) samples at the sorted u (R, N) in [0, 1] of the PDFs constant on each bin: bins (R, M + 1)
    increasing edges, weights (R, M) >= 0 (`weight_eps` is added to each), the CDF linear in a bin."""
    n_bins = weights.shape[1]
    w = weights + weight_eps
    total = w.sum(dim=-1, keepdim=True, dtype=torch.float64).to(w.dtype) if exact_total else \
        w.sum(dim=-1, keepdim=True)
    pdf = w / total
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1)], dim=-1)  # (R, M + 1)
    cdf[:, -1] = 1.0  # remove the cumulative rounding error at the top
    u = u.contiguous()
    # bin k holds u in [cdf[k], cdf[k+1]); right=True puts u == cdf[k] into bin k
    above = torch.searchsorted(cdf, u, right=True).clamp(1, n_bins)
    below = above - 1
    cdf_lo, cdf_hi = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    bin_lo, bin_hi = torch.gather(bins, 1, below), torch.gather(bins, 1, above)
    denom = cdf_hi - cdf_lo
    denom = torch.where(denom < 1e-12, torch.ones_like(denom), denom)
    frac = ((u - cdf_lo) / denom).clamp(0.0, 1.0)
    return bin_lo + frac * (bin_hi - bin_lo)


def invert_cdf(bins: torch.Tensor, weights: torch.Tensor, u: torch.Tensor, weight_eps: float) -> torch.Tensor:
    """`invert_cdf_torch` with the exact total, by the native kernel where it runs (CPU float32 /
    float64 tensors): inference's sampling. u (R, N) or (N,) shared by every row."""
    bins, weights = bins.detach(), weights.detach()
    u = u.detach().to(dtype=weights.dtype, device=weights.device).expand(weights.shape[0], u.shape[-1])
    if weights.dtype in (torch.float32, torch.float64) and bins.dtype == weights.dtype and \
            use_native("pdf", bins, weights, u):
        from ngpkit.ops.native import load

        if u.stride(1) != 1:
            u = u.contiguous()
        return load("pdf").invert_cdf(bins.contiguous(), weights.contiguous(), u, float(weight_eps),
                                      torch.get_num_threads())
    return invert_cdf_torch(bins, weights, u, weight_eps, exact_total=True)
