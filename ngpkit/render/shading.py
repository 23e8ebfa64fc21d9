"""Inference over samples that come K per ray, ray after ray (a proposal sampler's, a uniform
one's): dense (R, K) tensors, no packing (`render_intervals`), and their colour with the view
direction's encoding, and in fp32 the colour MLP's first-layer product with it and the appearance
vector, computed once per ray instead of once per sample (`color_per_ray`). The colour is
evaluated only where a sample's weight exceeds `COLOR_WEIGHT_CUTOFF` (the rest add at most that
much of their colour each). A renderer's shortcut over `NgpField.color`; the field itself sees
samples only."""

from __future__ import annotations

import torch

from ngpkit.encodings.sh import sh_encode
from ngpkit.fields.ngp import NgpField
from ngpkit.volume import TRANSMITTANCE_CUTOFF, RenderOutput, dense_weights, shade_intervals

# Samples with less weight than this are not coloured at inference (their colour counts as black):
# each changes its pixel by less than this fraction of its colour. Past an opaque surface and in
# empty air most of a proposal sampler's samples lie below it.
COLOR_WEIGHT_CUTOFF = 1e-4


def color_per_ray(field: NgpField, h: torch.Tensor, ray_dirs: torch.Tensor, samples_per_ray: int,
                  appearance: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:
    """RGB (R K, 3) of the features `h` (R K, F) from `field.geometry`, with one direction per ray
    `ray_dirs` (R, 3) and one appearance vector (appearance_dim,) for every sample: the numbers of
    `field.color` with each ray's direction repeated K times (in fp32 up to rounding). `rows` (N,):
    the flat (ray * K + sample) indices of the samples to colour, RGB (N, 3) of those only."""
    n_rays, width = ray_dirs.shape[0], h.shape[1]
    if rows is not None:
        h = h.index_select(0, rows)
    expected = n_rays * samples_per_ray if rows is None else rows.numel()
    if h.shape[0] != expected or torch.is_grad_enabled():
        raise ValueError(f"color_per_ray: inference only, for {n_rays} x {samples_per_ray} samples"
                         f"{'' if rows is None else f' ({expected} of them chosen)'}, "
                         f"got {h.shape[0]} (gradients {'on' if torch.is_grad_enabled() else 'off'})")
    if field.appearance_dim and (appearance is None or appearance.shape != (field.appearance_dim,)):
        raise ValueError(f"color_per_ray: expected one appearance vector ({field.appearance_dim},), got "
                         f"{None if appearance is None else tuple(appearance.shape)}")
    mlp = field.color_mlp
    if mlp.precision == "fp32":  # the direction's and appearance's product once per ray
        per_ray = sh_encode(ray_dirs.float())
        if field.appearance_dim:
            per_ray = torch.cat([per_ray, appearance.float().expand(n_rays, -1)], dim=1)
        ray_of_row = None if rows is None else torch.div(rows, samples_per_ray, rounding_mode="floor")
        return mlp.forward_grouped(h.float().contiguous(), per_ray, ray_of_row).float()
    sh = sh_encode(ray_dirs.float())
    inp = torch.empty(h.shape[0], width + 16 + field.appearance_dim, dtype=torch.float32, device=h.device)
    inp[:, :width] = h
    if rows is None:
        inp.view(n_rays, samples_per_ray, -1)[:, :, width:width + 16] = sh[:, None, :]
    else:
        inp[:, width:width + 16] = sh.index_select(0, torch.div(rows, samples_per_ray, rounding_mode="floor"))
    if field.appearance_dim:
        inp[:, width + 16:] = appearance
    return mlp(inp).float()


def render_intervals(field: NgpField, origins: torch.Tensor, dirs: torch.Tensor, view_dirs: torch.Tensor | None,
                     t_mids: torch.Tensor, deltas: torch.Tensor, appearance: torch.Tensor | None,
                     background: torch.Tensor) -> RenderOutput:
    """rgb (R, 3), depth (R,), opacity (R,) of rays o + t d with K intervals each (midpoints and
    lengths (R, K)), the colour seen along `view_dirs` where given (NDC) else `dirs`
    (`volume.composite_intervals`' quadrature)."""
    n_rays, k = t_mids.shape
    points = origins[:, None, :] + dirs[:, None, :] * t_mids[..., None]  # sample_points' rounding
    sigma, features = field.geometry(points.view(-1, 3))
    weights = dense_weights(sigma.view(n_rays, k).to(t_mids), deltas, TRANSMITTANCE_CUTOFF)
    rows = (weights.view(-1) > COLOR_WEIGHT_CUTOFF).nonzero().squeeze(1)
    rgb = torch.zeros(n_rays * k, 3, dtype=t_mids.dtype, device=t_mids.device)
    if rows.numel():
        rgb[rows] = color_per_ray(field, features, dirs if view_dirs is None else view_dirs, k, appearance,
                                  rows).to(t_mids)
    return shade_intervals(weights, rgb.view(n_rays, k, 3), t_mids, background)
