"""Rounding to a narrower float format with a straight-through gradient: the PyTorch references'
model of kernels that read values in bf16 or fp16 and compute in float."""

from __future__ import annotations

import torch


class _RoundValues(torch.autograd.Function):
    """Forward: round to `dtype` (kept in the input dtype). Backward: identity."""

    @staticmethod
    def forward(ctx, t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        return t.to(dtype).to(t.dtype)

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, None]:
        return g, None


def round_values(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """t rounded to `dtype` (round to nearest even) and back; the gradient passes unchanged."""
    return _RoundValues.apply(t, dtype)
