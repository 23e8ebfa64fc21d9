"""Stateless volume rendering over packed samples; the field is a callback. The one renderer of
every marching radiance method, in training (`render_packed`) and inference
(`ngpkit.render.rounds.render_rounds`, which composites each round's shaded samples with the same
`composite`).

`field_fn(points[S,3], dirs[S,3]) -> (sigma[S], rgb[S,3])` evaluates the radiance field; samples come from a
sampler (e.g. OccupancyGrid.march) as ngpkit.ops.packed_samples.PackedSamples. Fields are evaluated at the
midpoint of each sample interval. Depth is the expected ray parameter sum_i w_i t_i (not divided by the
opacity): a distance in the frame of the rays when their directions are unit length. The background
colour fills the remaining transmittance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ngpkit.errors import NgpError
from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.volume import TRANSMITTANCE_CUTOFF, RenderOutput, composite, interval_alpha, transmittance

FieldFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
DensityFn = Callable[[torch.Tensor], torch.Tensor]  # points [S,3] -> sigma [S]


@dataclass
class SplitField:
    """A field in two halves: `geometry(points[S,3]) -> (sigma[S], features[S,F])` and
    `color(features[K,F], dirs[K,3]) -> rgb[K,3]`; optionally the colour by ray,
    `color_by_ray(features[K,F], ray_dirs[L,3], ray_of[K]) -> rgb[K,3]` (sample i seen along
    ray_dirs[ray_of[i]]), for a field that encodes a direction once per ray instead of per sample."""

    geometry: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
    color: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    color_by_ray: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None

    @staticmethod
    def of(field_fn: FieldFn) -> SplitField:
        """A whole field as two halves: the geometry is its density (the points its features),
        the colour evaluates it again (twice the work on the coloured samples: simple fields)."""
        return SplitField(geometry=lambda points: (field_fn(points, points)[0], points),
                          color=lambda points, dirs: field_fn(points, dirs)[1])


def sample_points(origins: torch.Tensor, dirs: torch.Tensor, samples: PackedSamples,
                  view_dirs: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Midpoint positions [S,3] and the matching ray directions [S,3] of packed samples (those of
    `view_dirs` [R,3] when given: the world directions of rays marched in a warped space, NDC)."""
    ray_dirs = dirs.index_select(0, samples.ray_indices)
    points = origins.index_select(0, samples.ray_indices) + ray_dirs * samples.t_mids[:, None]
    if view_dirs is not None:
        ray_dirs = view_dirs.index_select(0, samples.ray_indices)
    return points, ray_dirs


def with_background(rgb: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor | None) -> torch.Tensor:
    """`rgb` (R, 3) with the background, (3,) or (R, 3), filling what the opacity leaves (None: none)."""
    if background is None:
        return rgb
    background = torch.as_tensor(background, dtype=rgb.dtype, device=rgb.device)
    if background.shape not in ((3,), (rgb.shape[0], 3)):
        raise NgpError(f"render: background must be (3,) or ({rgb.shape[0]}, 3), got {tuple(background.shape)}")
    return rgb + (1.0 - opacity)[:, None] * background


def _evaluate(field_fn: FieldFn, points: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    sigma, rgb = field_fn(points, dirs)
    n = points.shape[0]
    sigma = sigma.reshape(-1)
    if sigma.shape != (n,) or rgb.shape != (n, 3):
        raise NgpError(
            f"render: field_fn must return sigma [{n}] and rgb [{n},3], got {tuple(sigma.shape)}, {tuple(rgb.shape)}"
        )
    return sigma, rgb


@torch.no_grad()
def visible_samples(density_fn: DensityFn, origins: torch.Tensor, dirs: torch.Tensor, samples: PackedSamples, *,
                    alpha_threshold: float = 1e-2, transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
                    transmittance_in: torch.Tensor | None = None) -> PackedSamples:
    """The samples that matter (nerfacc's two-pass estimator): densities of every candidate without
    gradients, then only the samples whose alpha is at least `alpha_threshold` and that lie before
    the ray's transmittance (times `transmittance_in` per ray, for rays already partly opaque) falls
    below `transmittance_threshold`. Rendering the survivors changes a pixel by at most the dropped
    weight: the low-alpha samples and the < threshold remainder behind an opaque point."""
    if samples.n_samples == 0:
        return samples
    points, _ = sample_points(origins, dirs, samples)
    sigma = density_fn(points).reshape(-1)
    return samples.select(visible_mask(sigma, samples, alpha_threshold, transmittance_threshold, transmittance_in))


@torch.no_grad()
def visible_mask(sigma: torch.Tensor, samples: PackedSamples, alpha_threshold: float = 1e-2,
                 transmittance_threshold: float = TRANSMITTANCE_CUTOFF, transmittance_in: torch.Tensor | None = None) -> torch.Tensor:
    """Which packed samples of densities `sigma` are visible (see `visible_samples`)."""
    sigma = sigma.detach().reshape(-1).to(samples.t0.dtype)
    deltas = samples.deltas
    trans = transmittance(sigma, deltas, samples.ray_indices, samples.packed_info)
    if transmittance_in is not None:
        trans = trans * transmittance_in.to(trans.dtype).index_select(0, samples.ray_indices)
    alpha = interval_alpha(sigma * deltas)
    return (alpha >= alpha_threshold) & (trans >= transmittance_threshold)


def render_packed(
    field_fn: FieldFn,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    samples: PackedSamples,
    *,
    background: torch.Tensor | None = None,
    transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
    view_dirs: torch.Tensor | None = None,
) -> RenderOutput:
    """Differentiable render of all given samples (training): one field call, one compositing pass
    (`view_dirs`: see `sample_points`)."""
    points, ray_dirs = sample_points(origins, dirs, samples, view_dirs)
    sigma, rgb = _evaluate(field_fn, points, ray_dirs)
    out = composite(
        sigma, rgb, samples.deltas, samples.t_mids, samples.ray_indices, samples.n_rays,
        packed_info=samples.packed_info, transmittance_threshold=transmittance_threshold,
    )  # fmt: skip
    rgb = with_background(out.rgb, out.opacity, background)
    return RenderOutput(rgb=rgb, depth=out.depth, opacity=out.opacity, weights=out.weights, n_samples=samples.n_samples,
                        sigmas=sigma)
