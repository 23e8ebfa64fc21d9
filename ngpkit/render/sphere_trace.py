"""Sphere tracing of a signed-distance callback (for rendering learned SDFs)."""

from __future__ import annotations

from collections.abc import Callable

import torch


@torch.no_grad()
def sphere_trace(sdf: Callable[[torch.Tensor], torch.Tensor], origins: torch.Tensor, dirs: torch.Tensor,
                 t_near: torch.Tensor, t_far: torch.Tensor, active: torch.Tensor, iterations: int = 128,
                 eps: float = 2e-4, step_scale: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
    """March each active ray by the field value until |sdf| < eps (hit) or t > t_far (miss).
    `step_scale` < 1 guards against a learned field that overestimates distances. Returns t, hit."""
    t = t_near.clone()
    hit = torch.zeros_like(active)
    idx = active.nonzero()[:, 0]
    for _ in range(iterations):
        if idx.numel() == 0:
            break
        d = sdf(origins[idx] + t[idx, None] * dirs[idx])
        close = d.abs() < eps
        hit[idx[close]] = True
        t[idx] = t[idx] + torch.where(close, torch.zeros_like(d), d * step_scale)
        alive = ~close & (t[idx] <= t_far[idx])
        idx = idx[alive]
    return t, hit
