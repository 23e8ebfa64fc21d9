"""Near-camera gradient scaling ("Floaters No More", Philip and Deschaintre 2023).

A point close to a camera is covered by many of that camera's rays and by few of any other's, so
in training it receives a large share of the gradient, all of it from one view: the cheapest way
to fit that view is semi-transparent density right in front of it ("floaters", the fog of a
handheld capture seen from elsewhere). Scaling each sample's gradient by min(1, (t / d)^2), t its
distance from the ray's origin, cancels the r^-2 growth of ray density towards the camera within
distance d and leaves the forward pass (what is rendered) unchanged.
"""

from __future__ import annotations

import torch


class _ScaleGradient(torch.autograd.Function):
    """Identity forward; the incoming gradient times `scale` (broadcast over trailing dims)."""

    @staticmethod
    def forward(ctx, value: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(scale)
        return value.view_as(value)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (scale,) = ctx.saved_tensors
        return grad * scale.reshape(scale.shape + (1,) * (grad.ndim - scale.ndim)).to(grad.dtype), None


def scale_gradient(value: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """`value` unchanged, with its gradient multiplied by `scale` ([S] for a [S] or [S, C] value)."""
    if scale.shape != value.shape[: scale.ndim]:
        raise ValueError(f"scale_gradient: scale {tuple(scale.shape)} does not lead value {tuple(value.shape)}")
    return _ScaleGradient.apply(value, scale.detach())


def near_camera_scale(t: torch.Tensor, distance: float) -> torch.Tensor:
    """min(1, (t / distance)^2) per sample at distance `t` from its camera (0 < distance)."""
    if not distance > 0:
        raise ValueError(f"near_camera_scale: distance must be positive, got {distance}")
    return (t / distance).square().clamp(max=1.0)
