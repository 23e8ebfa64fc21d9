"""Inference over samples that come K per ray, ray after ray (a proposal sampler's, a uniform
one's): dense (R, K) tensors, no packing (`render_intervals`), and their colour with the view
direction's encoding, and in fp32 the colour MLP's first-layer product with it and the appearance
vector, computed once per ray instead of once per sample (`color_per_ray`; `color_by_ray` for
samples of any rays in any order, a march's). A renderer's shortcut over `NgpField.color`; the
field itself sees samples only."""

from __future__ import annotations

import torch

from ngpkit.encodings.sh import sh_encode
from ngpkit.fields.ngp import NgpField
from ngpkit.volume import RenderOutput, composite_intervals


def color_per_ray(field: NgpField, h: torch.Tensor, ray_dirs: torch.Tensor, samples_per_ray: int,
                  appearance: torch.Tensor | None = None) -> torch.Tensor:
    """RGB (R K, 3) of the features `h` (R K, F) from `field.geometry`, with one direction per ray
    `ray_dirs` (R, 3) and one appearance vector (appearance_dim,) for every sample: the numbers of
    `field.color` with each ray's direction repeated K times (in fp32 up to rounding)."""
    n_rays, width = ray_dirs.shape[0], h.shape[1]
    if h.shape[0] != n_rays * samples_per_ray or torch.is_grad_enabled():
        raise ValueError(f"color_per_ray: inference only, for {n_rays} x {samples_per_ray} samples, "
                         f"got {h.shape[0]} (gradients {'on' if torch.is_grad_enabled() else 'off'})")
    check_appearance("color_per_ray", field, appearance)
    mlp = field.color_mlp
    if mlp.precision == "fp32":  # the direction's and appearance's product once per ray
        return mlp.forward_grouped(h.float().contiguous(), per_ray_input(field, ray_dirs, appearance)).float()
    inp = torch.empty(n_rays, samples_per_ray, width + 16 + field.appearance_dim, dtype=torch.float32,
                      device=h.device)
    inp[:, :, :width] = h.view(n_rays, samples_per_ray, width)
    inp[:, :, width:width + 16] = sh_encode(ray_dirs.float())[:, None, :]
    if field.appearance_dim:
        inp[:, :, width + 16:] = appearance
    return mlp(inp.view(n_rays * samples_per_ray, -1)).float()


def color_by_ray(field: NgpField, h: torch.Tensor, ray_dirs: torch.Tensor, ray_of: torch.Tensor,
                 appearance: torch.Tensor | None = None) -> torch.Tensor:
    """RGB (K, 3) of the features `h` (K, F) of samples from any rays in any order, sample i seen
    along `ray_dirs[ray_of[i]]` (ray_dirs (L, 3), ray_of (K,) int64), with one appearance vector
    for every sample: `field.color`'s numbers (up to rounding in fp32), with the direction's
    encoding, and in fp32 its product with the colour MLP's first layer, once per ray (a march's
    visible samples: an 800x800 lego frame colours 1.7 M samples in at most 0.53 M rays' rounds)."""
    if torch.is_grad_enabled() or ray_of.shape != (h.shape[0],):
        raise ValueError(f"color_by_ray: inference only, with one ray per sample ({h.shape[0]}), got "
                         f"{tuple(ray_of.shape)} (gradients {'on' if torch.is_grad_enabled() else 'off'})")
    check_appearance("color_by_ray", field, appearance)
    mlp = field.color_mlp
    if mlp.precision != "fp32":  # one buffer per sample, as field.color builds it
        rows = None if appearance is None else appearance.expand(h.shape[0], -1)
        return field.color(h, ray_dirs.index_select(0, ray_of), rows)
    return mlp.forward_grouped(h.float().contiguous(), per_ray_input(field, ray_dirs, appearance),
                               group_index=ray_of).float()


def check_appearance(caller: str, field: NgpField, appearance: torch.Tensor | None) -> None:
    """A clear error unless `appearance` is the one vector (appearance_dim,) a field with embeddings needs."""
    if field.appearance_dim and (appearance is None or appearance.shape != (field.appearance_dim,)):
        raise ValueError(f"{caller}: expected one appearance vector ({field.appearance_dim},), got "
                         f"{None if appearance is None else tuple(appearance.shape)}")


def per_ray_input(field: NgpField, ray_dirs: torch.Tensor, appearance: torch.Tensor | None) -> torch.Tensor:
    """(L, 16 + appearance_dim): each ray's direction encoding and the appearance vector, the
    colour MLP's input columns that a ray's samples share."""
    per_ray = torch.empty(ray_dirs.shape[0], 16 + field.appearance_dim, dtype=torch.float32, device=ray_dirs.device)
    sh_encode(ray_dirs.float(), out=per_ray[:, :16])
    if field.appearance_dim:
        per_ray[:, 16:] = appearance.float()
    return per_ray


def render_intervals(field: NgpField, origins: torch.Tensor, dirs: torch.Tensor, view_dirs: torch.Tensor | None,
                     t_mids: torch.Tensor, deltas: torch.Tensor, appearance: torch.Tensor | None,
                     background: torch.Tensor) -> RenderOutput:
    """rgb (R, 3), depth (R,), opacity (R,) of rays o + t d with K intervals each (midpoints and
    lengths (R, K)), the colour seen along `view_dirs` where given (NDC) else `dirs`
    (`volume.composite_intervals`' quadrature)."""
    n_rays, k = t_mids.shape
    points = origins[:, None, :] + dirs[:, None, :] * t_mids[..., None]  # sample_points' rounding
    sigma, features = field.geometry(points.view(-1, 3))
    rgb = color_per_ray(field, features, dirs if view_dirs is None else view_dirs, k, appearance)
    return composite_intervals(sigma.view(n_rays, k).to(t_mids), rgb.view(n_rays, k, 3).to(t_mids), t_mids, deltas,
                               background=background)
