"""Volume rendering's quadrature, the one module that samplers and renderers share: weights,
transmittance and compositing, for dense (R, K) samples and for packed ones.

Dense samples, NeRF's (R, S) per ray, with the numerics of the original code:

    delta_i = t_{i+1} - t_i  (the last one is ``far_delta``, 1e10 = "to infinity"), times |d|
    alpha_i = 1 - exp(-sigma_i delta_i)
    T_i     = prod_{j<i} (1 - alpha_j + 1e-10)       (exclusive cumulative product)
    w_i     = T_i alpha_i,   C = sum_i w_i c_i,   depth = sum_i w_i t_i,   opacity = sum_i w_i

and a background colour b composited as C + (1 - opacity) b (e.g. white for objects rendered on white).
Intervals that come a fixed K per ray (a proposal sampler's, `composite_intervals`) and packed
samples (marching samplers', `composite`, `packed_weights`, `transmittance`) use
T_i = exp(-sum_{j<i} sigma_j delta_j), and drop samples whose transmittance fell below
`TRANSMITTANCE_CUTOFF` (Instant-NGP's early ray termination).
``depth`` is the expected termination depth without renormalisation (as in the original code);
divide by ``opacity`` for the depth of the visible surface.
"""

from __future__ import annotations

import torch

from ngpkit.ops.composite import TRANSMITTANCE_CUTOFF, composite, exclusive_optical_depth, interval_alpha, transmittance
from ngpkit.ops.render_output import RenderOutput

__all__ = ["TRANSMITTANCE_CUTOFF", "TRANSMITTANCE_EPS", "RenderOutput", "composite", "composite_dense",
           "composite_intervals", "dense_weights", "interval_alpha", "packed_weights", "render_weights",
           "sample_deltas", "transmittance"]

TRANSMITTANCE_EPS = 1e-10


def sample_deltas(t: torch.Tensor, dirs_norm: torch.Tensor | None = None, far_delta: float = 1e10) -> torch.Tensor:
    """Interval lengths (R, S): t_{i+1} - t_i, ``far_delta`` for the last sample, scaled by |d|."""
    deltas = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], far_delta)], dim=-1)
    if dirs_norm is not None:
        deltas = deltas * dirs_norm[:, None]
    return deltas


def render_weights(
    sigma: torch.Tensor, t: torch.Tensor, dirs_norm: torch.Tensor | None = None, far_delta: float = 1e10
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(weights, transmittance, alpha), each (R, S), from densities and sample depths."""
    if sigma.ndim != 2 or t.shape != sigma.shape:
        raise ValueError(f"render_weights: sigma and t must both be (R, S), got {tuple(sigma.shape)}, {tuple(t.shape)}")
    if dirs_norm is not None and dirs_norm.shape != sigma.shape[:1]:
        raise ValueError(f"render_weights: dirs_norm must be (R,) = ({sigma.shape[0]},), got {tuple(dirs_norm.shape)}")
    alpha = 1.0 - torch.exp(-sigma * sample_deltas(t, dirs_norm, far_delta))
    keep = 1.0 - alpha + TRANSMITTANCE_EPS
    transmittance = torch.cumprod(torch.cat([torch.ones_like(keep[:, :1]), keep[:, :-1]], dim=-1), dim=-1)
    return alpha * transmittance, transmittance, alpha


def composite_dense(
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    t: torch.Tensor,
    dirs_norm: torch.Tensor | None = None,
    far_delta: float = 1e10,
    background: torch.Tensor | None = None,
) -> RenderOutput:
    """Composite dense samples along each ray -> rgb (R, 3), depth (R,), opacity (R,), weights
    (R, S).

    ``dirs_norm`` (R,) is |d| when ray directions are not unit length (t, and so depth, is then
    in units of d). ``background`` ((3,) or (R, 3)) fills the remaining transmittance; None adds
    nothing (black).
    """
    if rgb.shape != (*sigma.shape, 3):
        raise ValueError(f"composite: rgb must be (R, S, 3) = {(*sigma.shape, 3)}, got {tuple(rgb.shape)}")
    weights, _, _ = render_weights(sigma, t, dirs_norm, far_delta)
    color = torch.sum(weights[..., None] * rgb, dim=-2)
    opacity = weights.sum(dim=-1)
    depth = torch.sum(weights * t, dim=-1)
    if background is not None:
        color = color + (1.0 - opacity)[:, None] * background.to(color)
    return RenderOutput(rgb=color, depth=depth, opacity=opacity, weights=weights)


def composite_intervals(sigma: torch.Tensor, rgb: torch.Tensor, t_mids: torch.Tensor, deltas: torch.Tensor, *,
                        background: torch.Tensor | None = None,
                        transmittance_threshold: float = TRANSMITTANCE_CUTOFF) -> RenderOutput:
    """The quadrature of `ngpkit.render.packed` (T_i = exp(-sum_{j<i} sigma_j delta_j), alpha_i =
    1 - exp(-sigma_i delta_i), samples at T_i < `transmittance_threshold` dropped) over intervals
    that come a fixed K per ray, as (R, K) tensors: a proposal sampler's, with no packing to walk.
    Returns rgb (R, 3), depth (R,) (sum_i w_i t_i, not divided by the opacity), opacity (R,)."""
    if rgb.shape != (*sigma.shape, 3) or t_mids.shape != sigma.shape or deltas.shape != sigma.shape:
        raise ValueError(f"composite_intervals: need sigma, t_mids, deltas (R, K) and rgb (R, K, 3), got "
                         f"{tuple(sigma.shape)}, {tuple(t_mids.shape)}, {tuple(deltas.shape)}, {tuple(rgb.shape)}")
    weights = dense_weights(sigma, deltas, transmittance_threshold)
    color = torch.einsum("rk,rkc->rc", weights, rgb)
    opacity = weights.sum(dim=-1)
    if background is not None:
        color = color + (1.0 - opacity)[:, None] * background.to(color)
    return RenderOutput(rgb=color, depth=(weights * t_mids).sum(dim=-1), opacity=opacity)


def dense_weights(sigma: torch.Tensor, deltas: torch.Tensor, transmittance_threshold: float = 0.0) -> torch.Tensor:
    """Volume-rendering weights (R, K) of densities and interval lengths (R, K) along each ray;
    samples whose transmittance is below `transmittance_threshold` get none (as the packed renderer's)."""
    tau = sigma * deltas
    transmittance = torch.exp(-(torch.cumsum(tau, dim=-1) - tau))  # exclusive: the depth in front of each sample
    weights = transmittance * interval_alpha(tau)
    return weights * (transmittance >= transmittance_threshold) if transmittance_threshold > 0 else weights


def packed_weights(sigmas: torch.Tensor, deltas: torch.Tensor, ray_indices: torch.Tensor,
                   packed_info: torch.Tensor) -> torch.Tensor:
    """Volume-rendering weights T_i (1 - exp(-sigma_i d_i)) per packed sample, differentiable."""
    tau = sigmas * deltas
    return torch.exp(-exclusive_optical_depth(tau, ray_indices, packed_info)) * interval_alpha(tau)
