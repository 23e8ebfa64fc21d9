"""Stateless volume rendering over packed samples; the field is a callback. The one renderer of
every marching radiance method, in training (`render_packed`) and inference (`render_rounds`,
which calls `render_packed` once per round).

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
from ngpkit.volume import TRANSMITTANCE_CUTOFF, composite, transmittance

FieldFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
DensityFn = Callable[[torch.Tensor], torch.Tensor]  # points [S,3] -> sigma [S]
# (origins, dirs, t_near, t_far, max_samples_per_ray) -> PackedSamples
MarchFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int], PackedSamples]
# the same with a start jitter per ray in [0, 1) or None
JitteredMarchFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor | None],
                           PackedSamples]


@dataclass
class SplitField:
    """A field in two halves: `geometry(points[S,3]) -> (sigma[S], features[S,F])` and
    `color(features[K,F], dirs[K,3]) -> rgb[K,3]`."""

    geometry: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
    color: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class Rendered:
    """Per-ray render outputs; `weights` is per sample for render_packed and empty for round-based rendering."""

    rgb: torch.Tensor  # (R, 3), background included
    opacity: torch.Tensor  # (R,)
    depth: torch.Tensor  # (R,)
    weights: torch.Tensor  # (S,)
    n_samples: int
    sigmas: torch.Tensor | None = None  # (S,) the field's densities (render_packed; with their gradients)


def sample_points(origins: torch.Tensor, dirs: torch.Tensor, samples: PackedSamples,
                  view_dirs: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Midpoint positions [S,3] and the matching ray directions [S,3] of packed samples (those of
    `view_dirs` [R,3] when given: the world directions of rays marched in a warped space, NDC)."""
    ray_dirs = dirs.index_select(0, samples.ray_indices)
    points = origins.index_select(0, samples.ray_indices) + ray_dirs * samples.t_mids[:, None]
    if view_dirs is not None:
        ray_dirs = view_dirs.index_select(0, samples.ray_indices)
    return points, ray_dirs


def _with_background(rgb: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor | None) -> torch.Tensor:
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
        trans = trans * transmittance_in.to(trans.dtype)[samples.ray_indices]
    alpha = -torch.expm1(-sigma * deltas)
    return (alpha >= alpha_threshold) & (trans >= transmittance_threshold)


@torch.no_grad()
def visible_samples_in_rounds(march_fn: JitteredMarchFn, density_fn: DensityFn, origins: torch.Tensor,
                              dirs: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor, *,
                              jitter: torch.Tensor | None, round_samples: int, max_samples_per_ray: int,
                              alpha_threshold: Callable[[torch.Tensor], float],
                              transmittance_threshold: float = TRANSMITTANCE_CUTOFF) -> tuple[PackedSamples, int]:
    """The visible samples of `visible_samples`, marched in rounds of `round_samples` per ray that
    stop a ray once it is opaque: the samples behind an opaque point, which the one-pass
    estimator marches and evaluates only to drop (on a trained lego grid 71 % of them: a ray that
    hits the object marches 88 samples, most inside it), are never marched. The same samples as
    one pass up to the lattice's rounding where rays resume. `march_fn` marches every ray's first
    round from `t_near` with `jitter` [R] and later ones from where each ray stopped, unjittered;
    `alpha_threshold(alpha of every marched sample) -> float` picks the threshold once all are
    known (called exactly once, with no samples too). Returns (the visible samples of all rays,
    packed and ordered, the marched count)."""
    n_rays = origins.shape[0]
    t_cur, t_far = t_near.to(torch.float32).clone(), t_far.to(torch.float32)
    trans = origins.new_ones(n_rays)
    alive = torch.arange(n_rays)
    rays, t0s, t1s, sigmas, trans_before = [], [], [], [], []
    used = 0
    while alive.numel() and used < max_samples_per_ray:
        k = min(round_samples, max_samples_per_ray - used)
        o, d = origins[alive], dirs[alive]
        samples = march_fn(o, d, t_cur[alive], t_far[alive], k, jitter if used == 0 else None)
        if samples.n_samples:
            points, _ = sample_points(o, d, samples)
            sigma = density_fn(points).reshape(-1).to(torch.float32)
            t_in = trans[alive]
            before = transmittance(sigma, samples.deltas, samples.ray_indices, samples.packed_info) \
                * t_in[samples.ray_indices]
            depth = torch.zeros(alive.numel()).index_add_(0, samples.ray_indices, sigma * samples.deltas)
            trans[alive] = t_in * torch.exp(-depth)
            rays.append(alive[samples.ray_indices])
            t0s.append(samples.t0)
            t1s.append(samples.t1)
            sigmas.append(sigma)
            trans_before.append(before)
        t_cur[alive] = samples.t_resume
        used += k
        alive = alive[(samples.packed_info[:, 1] == k) & (trans[alive] >= transmittance_threshold)]
    if not rays:
        alpha_threshold(torch.zeros(0))  # called once per call, samples or not (it may be a collective)
        empty = torch.zeros(0)
        return PackedSamples(torch.zeros(0, dtype=torch.int64), empty, empty.clone(),
                             torch.zeros(n_rays, 2, dtype=torch.int64), t_cur), 0
    ray_indices, t0, t1 = torch.cat(rays), torch.cat(t0s), torch.cat(t1s)
    sigma, before = torch.cat(sigmas), torch.cat(trans_before)
    alpha = -torch.expm1(-sigma * (t1 - t0))
    keep = (alpha >= alpha_threshold(alpha)) & (before >= transmittance_threshold)
    order = torch.sort(ray_indices[keep], stable=True)  # rounds were appended in order: stable keeps each ray's
    counts = torch.bincount(order.values, minlength=n_rays)
    packed_info = torch.stack([torch.cumsum(counts, 0) - counts, counts], dim=1)
    kept = PackedSamples(order.values, t0[keep][order.indices], t1[keep][order.indices], packed_info, t_cur)
    return kept, int(ray_indices.numel())


def render_packed(
    field_fn: FieldFn,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    samples: PackedSamples,
    *,
    background: torch.Tensor | None = None,
    transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
    view_dirs: torch.Tensor | None = None,
) -> Rendered:
    """Differentiable render of all given samples (training): one field call, one compositing pass
    (`view_dirs`: see `sample_points`)."""
    points, ray_dirs = sample_points(origins, dirs, samples, view_dirs)
    sigma, rgb = _evaluate(field_fn, points, ray_dirs)
    out = composite(
        sigma, rgb, samples.deltas, samples.t_mids, samples.ray_indices, samples.n_rays,
        packed_info=samples.packed_info, transmittance_threshold=transmittance_threshold,
    )  # fmt: skip
    rgb = _with_background(out.rgb, out.opacity, background)
    return Rendered(rgb, out.opacity, out.depth, out.weights, samples.n_samples, sigma)


@torch.no_grad()
def render_rounds(
    field_fn: FieldFn,
    march_fn: MarchFn,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    t_near: torch.Tensor | float,
    t_far: torch.Tensor | float,
    *,
    background: torch.Tensor | None = None,
    samples_per_round: int = 1 << 18,
    max_steps_per_round: int = 16,
    max_samples_per_ray: int = 1024,
    transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
    density_fn: DensityFn | None = None,
    alpha_threshold: float = 0.0,
    view_dirs: torch.Tensor | None = None,
    split_field: SplitField | None = None,
) -> Rendered:
    """Inference render that marches in rounds and drops finished rays (no gradients).

    Each round marches every live ray for k = clamp(samples_per_round / live rays, 1, max_steps_per_round)
    more samples from where it stopped, evaluates the field once, composites, and folds the round into the
    ray's colour with the transmittance so far (a small k wastes fewer samples behind opaque points
    at the price of more rounds: an 800x800 lego frame takes 1.75 s with 16, 1.95 s with 64). A ray
    stops when its marching ends, its transmittance falls below `transmittance_threshold` (tested
    after each round, so the rest of that round still adds at most the threshold's worth of
    weight), or it has `max_samples_per_ray` samples (never more).

    With `density_fn`, each round first finds the visible samples (`visible_samples`: densities without
    colour, then only samples with alpha >= `alpha_threshold` before the transmittance, carried over from
    earlier rounds, falls below the threshold) and evaluates the full field on those only.
    `view_dirs` [R,3]: the directions the field sees, when the rays are marched in a warped space.
    With `split_field` (a field in two halves), each round evaluates the geometry half once on
    every marched sample and the colour half on the visible ones only: the same pixels as
    `density_fn` + `field_fn`, without encoding the visible samples twice.
    """
    n_rays = origins.shape[0]
    t_cur = torch.as_tensor(t_near, dtype=torch.float32).expand(n_rays).clone()
    t_far = torch.as_tensor(t_far, dtype=torch.float32).expand(n_rays)
    rgb = origins.new_zeros(n_rays, 3)
    depth = origins.new_zeros(n_rays)
    trans = origins.new_ones(n_rays)
    alive = (t_cur < t_far).nonzero().squeeze(1)  # rays with nothing to march are done before the first round
    used = 0  # samples per live ray so far: every live ray got k samples in each round
    total = 0
    while alive.numel() and used < max_samples_per_ray:
        k = int(max(1, min(max_steps_per_round, samples_per_round // alive.numel(), max_samples_per_ray - used)))
        o, d = origins[alive], dirs[alive]
        samples = march_fn(o, d, t_cur[alive], t_far[alive], k)
        counts = samples.packed_info[:, 1]
        shaded, shade_fn = samples, field_fn
        vd = None if view_dirs is None else view_dirs[alive]
        if split_field is not None and samples.n_samples:
            shaded, shade_fn = _shade_visible(split_field, o, d, vd, samples, alpha_threshold, transmittance_threshold,
                                              trans[alive])
        elif density_fn is not None and samples.n_samples:
            shaded = visible_samples(density_fn, o, d, samples, alpha_threshold=alpha_threshold,
                                     transmittance_threshold=transmittance_threshold, transmittance_in=trans[alive])
        if shaded.n_samples:
            out = render_packed(shade_fn, o, d, shaded, transmittance_threshold=0.0, view_dirs=vd)
            t_alive = trans[alive]
            rgb[alive] += t_alive[:, None] * out.rgb
            depth[alive] += t_alive * out.depth
            trans[alive] = t_alive * (1.0 - out.opacity)
            total += shaded.n_samples
        t_cur[alive] = samples.t_resume
        used += k
        keep = (counts == k) & (trans[alive] >= transmittance_threshold)
        alive = alive[keep]
    opacity = 1.0 - trans
    return Rendered(_with_background(rgb, opacity, background), opacity, depth, origins.new_zeros(0), total)


def _shade_visible(split_field: SplitField, origins, dirs, view_dirs, samples: PackedSamples, alpha_threshold: float,
                   transmittance_threshold: float, transmittance_in: torch.Tensor) -> tuple[PackedSamples, FieldFn]:
    """(the visible samples, a field_fn that returns their precomputed densities and colours)."""
    points, ray_dirs = sample_points(origins, dirs, samples, view_dirs)
    sigma, features = split_field.geometry(points)
    keep = visible_mask(sigma, samples, alpha_threshold, transmittance_threshold, transmittance_in)
    sigma, rgb = sigma.reshape(-1)[keep], split_field.color(features[keep], ray_dirs[keep])

    def precomputed(points, dirs):
        return sigma, rgb

    return samples.select(keep), precomputed
