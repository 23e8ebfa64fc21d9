"""Colour of samples that come K per ray, ray after ray (a proposal sampler's, a uniform one's),
for inference: the view direction's encoding, and in fp32 the colour MLP's first-layer product
with it and the appearance vector, computed once per ray instead of once per sample. A renderer's
shortcut over `NgpField.color`; the field itself sees samples only."""

from __future__ import annotations

import torch

from ngpkit.encodings.sh import sh_encode
from ngpkit.fields.ngp import NgpField


def color_per_ray(field: NgpField, h: torch.Tensor, ray_dirs: torch.Tensor, samples_per_ray: int,
                  appearance: torch.Tensor | None = None) -> torch.Tensor:
    """RGB (R K, 3) of the features `h` (R K, F) from `field.geometry`, with one direction per ray
    `ray_dirs` (R, 3) and one appearance vector (appearance_dim,) for every sample: the numbers of
    `field.color` with each ray's direction repeated K times (in fp32 up to rounding)."""
    n_rays, width = ray_dirs.shape[0], h.shape[1]
    if h.shape[0] != n_rays * samples_per_ray or torch.is_grad_enabled():
        raise ValueError(f"color_per_ray: inference only, for {n_rays} x {samples_per_ray} samples, "
                         f"got {h.shape[0]} (gradients {'on' if torch.is_grad_enabled() else 'off'})")
    if field.appearance_dim and (appearance is None or appearance.shape != (field.appearance_dim,)):
        raise ValueError(f"color_per_ray: expected one appearance vector ({field.appearance_dim},), got "
                         f"{None if appearance is None else tuple(appearance.shape)}")
    mlp = field.color_mlp
    if mlp.precision == "fp32":  # the direction's and appearance's product once per ray
        per_ray = sh_encode(ray_dirs.float())
        if field.appearance_dim:
            per_ray = torch.cat([per_ray, appearance.float().expand(n_rays, -1)], dim=1)
        return mlp.forward_grouped(h.float().contiguous(), per_ray).float()
    inp = torch.empty(n_rays, samples_per_ray, width + 16 + field.appearance_dim, dtype=torch.float32,
                      device=h.device)
    inp[:, :, :width] = h.view(n_rays, samples_per_ray, width)
    inp[:, :, width:width + 16] = sh_encode(ray_dirs.float())[:, None, :]
    if field.appearance_dim:
        inp[:, :, width + 16:] = appearance
    return mlp(inp.view(n_rays * samples_per_ray, -1)).float()
