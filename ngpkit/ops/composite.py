"""Volume-rendering compositing over packed samples (no padding).

Samples of a ray are contiguous and ordered along the ray; `ray_indices[S]` (int64, sorted) names each
sample's ray, `packed_info[R, 2] = (start, count)` is the same layout per ray. With x_i = sigma_i delta_i:

    T_i = exp(-sum_{j<i} x_j),  alpha_i = 1 - exp(-x_i),  w_i = T_i alpha_i [T_i >= threshold]
    rgb = sum_i w_i c_i,  opacity = sum_i w_i,  depth = sum_i w_i t_i

The threshold implements Instant-NGP's early ray termination (a sample whose transmittance has already
fallen below TRANSMITTANCE_CUTOFF = 1e-4 contributes nothing); threshold 0 gives the plain quadrature (the native kernel stops
at T < 1e-30 even then, which changes nothing measurable and keeps it out of denormal arithmetic). Gradients flow to sigmas
and rgbs (deltas and t_mids are treated as constants by both implementations). The native backward is one
reverse pass per ray:

    dL/dsigma_k = delta_k ((m_k T_k - w_k) g_k - sum_{i>k} w_i g_i),   dL/dc_k = w_k dL/drgb,
    g_i = dL/dw_i + <dL/drgb, c_i> + dL/dopacity + dL/ddepth t_i,

because dw_k/dsigma_k = delta_k m_k T_k (1 - alpha_k) = delta_k (m_k T_k - w_k) and dw_i/dsigma_k = -delta_k w_i
for i > k. The reference gets the same numbers from autograd through a segmented cumsum.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ngpkit.errors import NgpError
from ngpkit.ops.backend import use_native
from ngpkit.ops.render_output import RenderOutput

# A sample whose transmittance has fallen below this adds nothing (Instant-NGP's early ray termination):
# no pixel changes by more than this much of its colour.
TRANSMITTANCE_CUTOFF = 1e-4


def interval_alpha(tau: torch.Tensor) -> torch.Tensor:
    """1 - exp(-tau): the opacity of intervals of optical depth `tau` >= 0, as -expm1(-tau). On
    the CPU in float32 or narrower it is computed in float64 and rounded (`_IntervalAlpha`):
    torch's CPU expm1 runs about 10x slower than its exp there (a 4096 x 32 tensor 0.66 ms against
    0.04), and in float64 1 - exp(-tau) is off by at most 1.1e-16, far below a float32 alpha's
    resolution wherever an interval adds anything to a pixel. Float64 inputs and other devices
    use expm1."""
    if tau.device.type != "cpu" or tau.dtype == torch.float64:
        return -torch.expm1(-tau)
    return _IntervalAlpha.apply(tau)


class _IntervalAlpha(torch.autograd.Function):
    """`interval_alpha` on the CPU: the float64 detour in the forward pass only; the gradient is
    expm1's own, d alpha / d tau = 1 - alpha, from the saved result (no float64 tensor is kept)."""

    @staticmethod
    def forward(ctx, tau: torch.Tensor) -> torch.Tensor:
        wide = tau.double().neg_()
        alpha = wide.exp_().neg_().add_(1.0).to(tau.dtype)
        ctx.save_for_backward(alpha)
        return alpha

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (alpha,) = ctx.saved_tensors
        return grad * (1.0 - alpha)


def packed_info_from_indices(ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """(start, count) per ray, int64 [R, 2], from sorted per-sample ray indices."""
    counts = torch.bincount(ray_indices, minlength=n_rays)
    if counts.numel() > n_rays:
        raise NgpError(f"composite: ray_indices reach {counts.numel() - 1} but n_rays is {n_rays}")
    starts = torch.cumsum(counts, 0) - counts
    return torch.stack([starts, counts], dim=1)


def _check(sigmas, rgbs, deltas, t_mids, ray_indices, n_rays) -> None:
    s = sigmas.shape[0] if sigmas.dim() == 1 else -1
    if s < 0 or rgbs.shape != (s, 3) or deltas.shape != (s,) or t_mids.shape != (s,) or ray_indices.shape != (s,):
        raise NgpError(
            "composite: expected sigmas [S], rgbs [S,3], deltas [S], t_mids [S], ray_indices [S]; got "
            f"{tuple(sigmas.shape)}, {tuple(rgbs.shape)}, {tuple(deltas.shape)}, {tuple(t_mids.shape)}, "
            f"{tuple(ray_indices.shape)}"
        )
    if ray_indices.dtype != torch.int64:
        raise NgpError(f"composite: ray_indices must be int64, got {ray_indices.dtype}")
    if n_rays < 0:
        raise NgpError(f"composite: n_rays must be >= 0, got {n_rays}")
    if s > 1 and bool((ray_indices[1:] < ray_indices[:-1]).any()):
        raise NgpError("composite: ray_indices must be sorted (samples of a ray contiguous)")


def exclusive_optical_depth(x: torch.Tensor, ray_indices: torch.Tensor, packed_info: torch.Tensor) -> torch.Tensor:
    """sum_{j<i} x_j over the earlier samples of each sample's ray: a global cumulative sum minus
    the ray's start value (in float64, so subtracting the offset loses nothing)."""
    if x.numel() == 0:
        return x
    acc = torch.cumsum(x.double(), 0)
    excl = torch.cat([acc.new_zeros(1), acc[:-1]])
    first = packed_info[:, 0].index_select(0, ray_indices)
    return (excl - excl.index_select(0, first)).to(x.dtype)


@torch.no_grad()
def transmittance(sigmas: torch.Tensor, deltas: torch.Tensor, ray_indices: torch.Tensor,
                  packed_info: torch.Tensor) -> torch.Tensor:
    """T_i = exp(-sum_{j<i} sigma_j delta_j) per packed sample (no gradients): the transmittance up
    to each sample, as `composite` uses it."""
    return torch.exp(-exclusive_optical_depth(sigmas * deltas, ray_indices, packed_info))


def composite_torch(
    sigmas: torch.Tensor,
    rgbs: torch.Tensor,
    deltas: torch.Tensor,
    t_mids: torch.Tensor,
    ray_indices: torch.Tensor,
    n_rays: int,
    transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
) -> RenderOutput:
    """Pure-PyTorch reference: exclusive optical depth per ray = global cumsum minus the ray's start value."""
    deltas, t_mids = deltas.detach(), t_mids.detach()
    x = sigmas * deltas
    if x.numel() == 0:
        zero = sigmas.sum() * 0  # keeps the graph connected for empty batches
        return RenderOutput(rgb=rgbs.new_zeros(n_rays, 3) + zero, depth=sigmas.new_zeros(n_rays) + zero,
                            opacity=sigmas.new_zeros(n_rays) + zero, weights=x)
    trans = torch.exp(-exclusive_optical_depth(x, ray_indices, packed_info_from_indices(ray_indices, n_rays)))
    alpha = -torch.expm1(-x)
    keep = (trans >= transmittance_threshold).to(x.dtype).detach()
    w = trans * alpha * keep
    rgb = rgbs.new_zeros(n_rays, 3).index_add(0, ray_indices, w[:, None] * rgbs)
    opacity = x.new_zeros(n_rays).index_add(0, ray_indices, w)
    depth = x.new_zeros(n_rays).index_add(0, ray_indices, w * t_mids)
    return RenderOutput(rgb=rgb, depth=depth, opacity=opacity, weights=w)


class _CompositeNative(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigmas, rgbs, deltas, t_mids, packed_info, threshold):
        from ngpkit.ops.native import load

        ext = load("composite")
        rgb, opacity, depth, w, trans = ext.forward(sigmas, rgbs, deltas, t_mids, packed_info, float(threshold))
        ctx.save_for_backward(rgbs, deltas, t_mids, packed_info, w, trans)
        ctx.threshold = float(threshold)
        return rgb, opacity, depth, w

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_op, g_depth, g_w):
        from ngpkit.ops.native import load

        rgbs, deltas, t_mids, packed_info, w, trans = ctx.saved_tensors
        n_rays = packed_info.shape[0]
        g_rgb = rgbs.new_zeros(n_rays, 3) if g_rgb is None else g_rgb.contiguous()
        g_op = w.new_zeros(n_rays) if g_op is None else g_op.contiguous()
        g_depth = w.new_zeros(n_rays) if g_depth is None else g_depth.contiguous()
        g_w = w.new_zeros(0) if g_w is None else g_w.contiguous()
        d_sig, d_rgb = load("composite").backward(
            g_rgb, g_op, g_depth, g_w, rgbs, deltas, t_mids, packed_info, w, trans, ctx.threshold
        )
        return d_sig, d_rgb, None, None, None, None


def composite(
    sigmas: torch.Tensor,
    rgbs: torch.Tensor,
    deltas: torch.Tensor,
    t_mids: torch.Tensor,
    ray_indices: torch.Tensor,
    n_rays: int,
    *,
    packed_info: torch.Tensor | None = None,
    transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
) -> RenderOutput:
    """Composite packed samples into per-ray colour, opacity and depth (see the module docstring).

    `packed_info` may be passed when the sampler already has it (it must match `ray_indices`);
    otherwise it is built here. Densities must be >= 0.
    """
    if packed_info is None:
        _check(sigmas, rgbs, deltas, t_mids, ray_indices, n_rays)
    if not use_native("composite", sigmas, rgbs, deltas, t_mids, ray_indices):
        return composite_torch(sigmas, rgbs, deltas, t_mids, ray_indices, n_rays, transmittance_threshold)
    if packed_info is None:
        packed_info = packed_info_from_indices(ray_indices, n_rays)
    elif packed_info.shape != (n_rays, 2) or packed_info.dtype != torch.int64:
        raise NgpError(
            f"composite: packed_info must be int64 [{n_rays}, 2], got {packed_info.dtype} {tuple(packed_info.shape)}"
        )
    dtype = sigmas.dtype
    out = _CompositeNative.apply(
        sigmas.contiguous(),
        rgbs.to(dtype).contiguous(),
        deltas.detach().to(dtype).contiguous(),
        t_mids.detach().to(dtype).contiguous(),
        packed_info.contiguous(),
        transmittance_threshold,
    )
    rgb, opacity, depth, w = out
    return RenderOutput(rgb=rgb, depth=depth, opacity=opacity, weights=w)
