"""The march in rounds: live rays marched a few samples at a time, each round from where the last
stopped, and retired once opaque, so that the samples behind an opaque point are never marched.
One generator (`RoundMarch`) and its two uses: the training march's visible samples
(`visible_samples_in_rounds`) and inference (`render_rounds`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.ops.raymarch import Marched
from ngpkit.render.packed import DensityFn, SplitField, sample_points, visible_mask, with_background
from ngpkit.volume import TRANSMITTANCE_CUTOFF, RenderOutput, composite, interval_alpha, transmittance

# (origins, dirs, t_near, t_far, max_samples_per_ray, start jitter per ray in [0, 1) or None) -> Marched
MarchFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor | None], Marched]


@dataclass
class Round:
    """One round of a march in rounds: the live rays, their samples of this round and the light
    that reaches them. Its consumer says how much light the round lets through (`attenuate`);
    a round it does not attenuate leaves the rays' transmittance as it was."""

    rays: torch.Tensor  # (L,) int64: the live rays, as indices into the batch
    origins: torch.Tensor  # (L, 3)
    dirs: torch.Tensor  # (L, 3)
    samples: PackedSamples  # this round's samples (ray_indices index `rays`)
    transmittance: torch.Tensor  # (L,) each live ray's transmittance before this round
    passed: torch.Tensor | None = None  # (L,) the fraction of that light the round lets through

    def attenuate(self, passed: torch.Tensor) -> None:
        self.passed = passed


class RoundMarch:
    """A march in rounds and its state: where each ray resumes (`t_resume`) and how much light
    reaches it (`transmittance`), both (R,). Iterating it yields the rounds (one pass only): each
    marches every live ray for k more samples from where it stopped (the first from `t_near` with
    `jitter` [R], later ones unjittered), k = `round_samples`, or with `samples_per_round`
    clamp(samples_per_round / live rays, 1, round_samples) (fewer rays left, more samples each),
    never past `max_samples_per_ray` in all. A ray is live until its marching ends (fewer than k
    samples in a round), its transmittance falls below `transmittance_threshold` (tested after
    each round), or it has its `max_samples_per_ray`; rays with nothing to march (t_near >= t_far)
    are done before the first round."""

    def __init__(self, march_fn: MarchFn, origins: torch.Tensor, dirs: torch.Tensor, t_near: torch.Tensor | float,
                 t_far: torch.Tensor | float, *, round_samples: int, max_samples_per_ray: int,
                 samples_per_round: int | None = None, jitter: torch.Tensor | None = None,
                 transmittance_threshold: float = TRANSMITTANCE_CUTOFF):
        n_rays = origins.shape[0]
        self.march_fn, self.origins, self.dirs, self.jitter = march_fn, origins, dirs, jitter
        self.round_samples, self.max_samples_per_ray = round_samples, max_samples_per_ray
        self.samples_per_round, self.transmittance_threshold = samples_per_round, transmittance_threshold
        self.t_resume = torch.as_tensor(t_near, dtype=torch.float32).expand(n_rays).clone()
        self.t_far = torch.as_tensor(t_far, dtype=torch.float32).expand(n_rays)
        self.transmittance = origins.new_ones(n_rays)

    def __iter__(self) -> Iterator[Round]:
        trans, t_resume, jitter = self.transmittance, self.t_resume, self.jitter
        alive = (t_resume < self.t_far).nonzero().squeeze(1)
        used = 0  # samples per live ray so far: every live ray got k samples in each round
        while alive.numel() and used < self.max_samples_per_ray:
            k = min(self.round_samples, self.max_samples_per_ray - used)
            if self.samples_per_round is not None:
                k = max(1, min(k, self.samples_per_round // alive.numel()))
            # index_select / index_copy_ rather than tensor[alive]: several times faster per round
            o, d = self.origins.index_select(0, alive), self.dirs.index_select(0, alive)
            marched = self.march_fn(o, d, t_resume.index_select(0, alive), self.t_far.index_select(0, alive), k,
                                    jitter.index_select(0, alive) if jitter is not None and not used else None)
            step = Round(alive, o, d, marched.samples, trans.index_select(0, alive))
            yield step
            trans_after = step.transmittance
            if step.passed is not None:
                trans_after = step.transmittance * step.passed
                trans.index_copy_(0, alive, trans_after)
            t_resume.index_copy_(0, alive, marched.t_resume)
            used += k
            alive = alive[(marched.samples.packed_info[:, 1] == k) & (trans_after >= self.transmittance_threshold)]


class VisibleInRounds(NamedTuple):
    """What `visible_samples_in_rounds` found: the visible samples, how many were marched, and
    each visible sample's position among the marched ones in the order the densities were asked."""

    samples: PackedSamples
    marched: int
    sources: torch.Tensor  # (K,) int64


@torch.no_grad()
def visible_samples_in_rounds(march_fn: MarchFn, density_fn: DensityFn, origins: torch.Tensor,
                              dirs: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor, *,
                              jitter: torch.Tensor | None, round_samples: int, max_samples_per_ray: int,
                              alpha_threshold: Callable[[torch.Tensor], float],
                              transmittance_threshold: float = TRANSMITTANCE_CUTOFF) -> VisibleInRounds:
    """The visible samples of `render.packed.visible_samples`, marched in rounds of `round_samples`
    per ray (`RoundMarch`): the samples behind an opaque point, which the one-pass estimator
    marches and evaluates only to drop (on a trained lego grid 71 % of them: a ray that hits the
    object marches 88 samples, most inside it), are never marched. The same samples as one pass
    up to the lattice's rounding where rays resume. `alpha_threshold(alpha of every marched
    sample) -> float` picks the threshold once all are known (called exactly once, with no
    samples too). Returns the visible samples of all rays, packed and ordered, the marched count,
    and where each visible sample was in the order `density_fn` saw the marched ones (so that the
    caller can pick what it computed along with the densities)."""
    n_rays = origins.shape[0]
    rays, t0s, t1s, sigmas, trans_before = [], [], [], [], []
    for step in RoundMarch(march_fn, origins, dirs, t_near, t_far, round_samples=round_samples,
                           max_samples_per_ray=max_samples_per_ray, jitter=jitter,
                           transmittance_threshold=transmittance_threshold):
        samples = step.samples
        if not samples.n_samples:
            continue
        points, _ = sample_points(step.origins, step.dirs, samples)
        sigma = density_fn(points).reshape(-1).to(torch.float32)
        before = transmittance(sigma, samples.deltas, samples.ray_indices, samples.packed_info) \
            * step.transmittance.index_select(0, samples.ray_indices)
        optical_depth = torch.zeros(step.rays.numel()).index_add_(0, samples.ray_indices, sigma * samples.deltas)
        step.attenuate(torch.exp(-optical_depth))
        rays.append(step.rays.index_select(0, samples.ray_indices))
        t0s.append(samples.t0)
        t1s.append(samples.t1)
        sigmas.append(sigma)
        trans_before.append(before)
    if not rays:
        alpha_threshold(torch.zeros(0))  # called once per call, samples or not (it may be a collective)
        empty = torch.zeros(0)
        none = torch.zeros(0, dtype=torch.int64)
        return VisibleInRounds(PackedSamples(none, empty, empty.clone(), torch.zeros(n_rays, 2, dtype=torch.int64)),
                               0, none.clone())
    ray_indices, t0, t1 = torch.cat(rays), torch.cat(t0s), torch.cat(t1s)
    sigma, before = torch.cat(sigmas), torch.cat(trans_before)
    alpha = interval_alpha(sigma * (t1 - t0))
    keep = (alpha >= alpha_threshold(alpha)) & (before >= transmittance_threshold)
    kept_at = keep.nonzero().squeeze(1)
    order = torch.sort(ray_indices.index_select(0, kept_at), stable=True)  # rounds in order: stable keeps each ray's
    counts = torch.bincount(order.values, minlength=n_rays)
    packed_info = torch.stack([torch.cumsum(counts, 0) - counts, counts], dim=1)
    sources = kept_at.index_select(0, order.indices)
    kept = PackedSamples(order.values, t0.index_select(0, sources), t1.index_select(0, sources), packed_info)
    return VisibleInRounds(kept, int(ray_indices.numel()), sources)


@torch.no_grad()
def render_rounds(
    field: SplitField,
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
    alpha_threshold: float = 0.0,
    view_dirs: torch.Tensor | None = None,
) -> RenderOutput:
    """Inference render in rounds (`RoundMarch`, no gradients, no jitter): each round marches
    every live ray for k = clamp(samples_per_round / live rays, 1, max_steps_per_round) more
    samples, evaluates the geometry half of `field` once on every marched sample and its colour
    half on the visible ones only (alpha >= `alpha_threshold`, before the transmittance, carried
    over from earlier rounds, falls below `transmittance_threshold`), composites them, and folds
    the round into the ray's colour with the transmittance so far. A small k wastes fewer samples
    behind opaque points at the price of more rounds (an 800x800 lego frame takes 1.75 s with 16,
    1.95 s with 64); a ray's last round still adds at most the threshold's worth of weight.
    `view_dirs` [R,3]: the directions the field sees, when the rays are marched in a warped space.
    """
    n_rays = origins.shape[0]
    rgb = origins.new_zeros(n_rays, 3)
    depth = origins.new_zeros(n_rays)
    total = 0
    march = RoundMarch(march_fn, origins, dirs, t_near, t_far, round_samples=max_steps_per_round,
                       max_samples_per_ray=max_samples_per_ray, samples_per_round=samples_per_round,
                       transmittance_threshold=transmittance_threshold)
    for step in march:
        if not step.samples.n_samples:
            continue
        vd = None if view_dirs is None else view_dirs.index_select(0, step.rays)
        shaded, sigma, colors = _shade_visible(field, step, vd, alpha_threshold, transmittance_threshold)
        if shaded.n_samples:
            out = composite(sigma, colors, shaded.deltas, shaded.t_mids, shaded.ray_indices, shaded.n_rays,
                            packed_info=shaded.packed_info, transmittance_threshold=0.0)
            t_in = step.transmittance
            rgb.index_add_(0, step.rays, t_in[:, None] * out.rgb)  # each live ray once: the += of rgb[rays]
            depth.index_add_(0, step.rays, t_in * out.depth)
            step.attenuate(1.0 - out.opacity)
            total += shaded.n_samples
    opacity = 1.0 - march.transmittance
    return RenderOutput(rgb=with_background(rgb, opacity, background), depth=depth, opacity=opacity, n_samples=total)


def _shade_visible(field: SplitField, step: Round, view_dirs: torch.Tensor | None, alpha_threshold: float,
                   transmittance_threshold: float) -> tuple[PackedSamples, torch.Tensor, torch.Tensor]:
    """(the visible samples of a round, their densities, their colours)."""
    samples = step.samples
    by_ray = field.color_by_ray is not None  # then no per-sample view directions are gathered
    points, ray_dirs = sample_points(step.origins, step.dirs, samples, None if by_ray else view_dirs)
    sigma, features = field.geometry(points)
    keep = visible_mask(sigma, samples, alpha_threshold, transmittance_threshold, step.transmittance)
    keep = keep.nonzero().squeeze(1)  # the positions once, for every tensor picked from
    kept = samples.select(keep)
    if by_ray:  # the directions of the rays with visible samples, and each one's ray
        seen = kept.packed_info[:, 1] > 0
        ray_of = (torch.cumsum(seen, 0) - 1).index_select(0, kept.ray_indices)
        dirs = (step.dirs if view_dirs is None else view_dirs).index_select(0, seen.nonzero().squeeze(1))
        colors = field.color_by_ray(features.index_select(0, keep), dirs, ray_of)
    else:
        colors = field.color(features.index_select(0, keep), ray_dirs.index_select(0, keep))
    return kept, sigma.reshape(-1).index_select(0, keep), colors
