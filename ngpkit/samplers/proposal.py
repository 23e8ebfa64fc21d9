"""Proposal sampling (mip-NeRF 360, Barron et al. 2022, section 2; nerfacto's hash-grid proposal
networks): small density-only fields say where along each ray the radiance field should be
sampled, so every ray gets a fixed, small number of samples however foggy the scene is.

A ray's interval [t_near, t_far] is parameterised by s in [0, 1] (`Spacing`: linear in t, or
linear in disparity 1/t). The first proposal network is evaluated at the midpoints of a uniform
partition of s (jittered in training), its weights w_i = T_i (1 - exp(-sigma_i dt_i)) become a
piecewise-constant PDF over s (plus `padding` per bin, so that no part of the ray is ever
abandoned), and the next partition's edges are its quantiles (stratified in training, exact
quantiles at inference). The last partition holds the samples the radiance field renders.

The proposal networks learn from the radiance field's weights alone, through the interlevel loss
of mip-NeRF 360 (eq. 13): each proposal histogram, summed over the proposal intervals that overlap
a final interval, must bound that interval's (detached) weight from above; the radiance field
gets no gradient from the proposals (the edges are detached).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from ngpkit.distributed import RowShare, rand_rows
from ngpkit.encodings.hashgrid import HashGridEncoding
from ngpkit.fields.ngp import MLP, domain_resolution, to_domain, trunc_exp
from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.ops.pdf import invert_cdf
from ngpkit.samplers.pdf import sample_pdf
from ngpkit.volume import dense_weights

SpacingKind = Literal["linear", "disparity", "piecewise"]


class ProposalDensity(nn.Module):
    """density(x) of points x in the box 0.5 +- 0.5 `domain_scale`, or anywhere with `contracted`
    (`to_domain`): a coarse hash grid and one narrow hidden layer."""

    def __init__(self, n_levels: int = 5, n_features: int = 2, log2_T: int = 17, n_min: int = 16,
                 n_max: int = 128, hidden: int = 16, domain_scale: float = 1.0, contracted: bool = False):
        super().__init__()
        self.domain_scale = float(domain_scale)
        self.contracted = bool(contracted)
        self.encoding = HashGridEncoding(dim=3, n_levels=n_levels, n_features=n_features, log2_T=log2_T,
                                         n_min=n_min, n_max=n_max)
        self.mlp = MLP(self.encoding.output_dim, hidden, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return trunc_exp(self.mlp(self.encoding(to_domain(x, self.domain_scale, self.contracted)))[:, 0].float())


@dataclass(frozen=True)
class Spacing:
    """The map s in [0, 1] -> t in [t_near, t_far] per ray: linear in t; linear in 1/t (mip-NeRF
    360's disparity spacing, for content that reaches far from cameras with a real near bound);
    or piecewise, nerfacto's spacing, linear in g(t) = t up to t = 1 and 2 - 1/t beyond (uniform
    over the first unit of distance, a subject's cube, and in disparity behind it): a camera inside
    the grid has a near bound of almost 0, where disparity spacing would put nearly every sample
    right in front of it."""

    kind: SpacingKind
    t_near: torch.Tensor  # (R,)
    t_far: torch.Tensor  # (R,)

    def to_t(self, s: torch.Tensor) -> torch.Tensor:
        near, far = self.t_near[:, None], self.t_far[:, None]
        if self.kind == "linear":
            return near + s * (far - near)
        if self.kind == "piecewise":
            g_near, g_far = _piecewise(near), _piecewise(far)
            g = g_near + s * (g_far - g_near)
            return torch.where(g < 1.0, g, 1.0 / (2.0 - g).clamp_min(1e-6))
        near = near.clamp_min(1e-6)
        far = torch.maximum(far, near)
        return 1.0 / (1.0 / near + s * (1.0 / far - 1.0 / near))


def _piecewise(t: torch.Tensor) -> torch.Tensor:
    """g(t) = t below 1, 2 - 1/t above (continuous, slope 1 at 1, bounded by 2)."""
    return torch.where(t < 1.0, t, 2.0 - 1.0 / t.clamp_min(1.0))


def packed_from_edges(t_edges: torch.Tensor) -> PackedSamples:
    """K samples per ray from interval edges (R, K + 1), packed ray after ray."""
    n_rays, k = t_edges.shape[0], t_edges.shape[1] - 1
    ray_indices = torch.arange(n_rays, device=t_edges.device).repeat_interleave(k)
    starts = torch.arange(n_rays, device=t_edges.device) * k
    packed_info = torch.stack([starts, torch.full_like(starts, k)], dim=1)
    return PackedSamples(ray_indices, t_edges[:, :-1].reshape(-1).contiguous(), t_edges[:, 1:].reshape(-1).contiguous(),
                         packed_info)


def _uniform_edges(n_rays: int, n_bins: int, generator: torch.Generator | RowShare | None,
                   device: torch.device) -> torch.Tensor:
    """(R, n_bins + 1) edges of s in [0, 1]: uniform, or with each inner edge jittered within half
    a bin (training: every part of the ray is sampled over the steps)."""
    edges = torch.linspace(0.0, 1.0, n_bins + 1).expand(n_rays, n_bins + 1).clone()
    if generator is not None:
        noise = rand_rows(generator, n_rays, n_bins - 1) - 0.5
        edges[:, 1:-1] += noise / n_bins
    return edges.to(device)


def _quantile_edges(s_edges: torch.Tensor, weights: torch.Tensor, n_bins: int, padding: float,
                    generator: torch.Generator | RowShare | None) -> torch.Tensor:
    """(R, n_bins + 1) edges at the quantiles of the histogram `weights` over `s_edges`: exact
    quantiles including 0 and 1 at inference (`invert_cdf`, native where it runs), stratified ones
    in training (`sample_pdf`, the reference with training's numerics); the end edges are 0 and 1
    either way (the whole ray stays covered)."""
    n_rays = s_edges.shape[0]
    if generator is None:
        edges = invert_cdf(s_edges, weights, torch.linspace(0.0, 1.0, n_bins + 1, device=weights.device), padding)
    else:
        u = (torch.arange(n_bins + 1) + rand_rows(generator, n_rays, n_bins + 1)) / (n_bins + 1)
        edges = sample_pdf(s_edges, weights, n_bins + 1, deterministic=False, weight_eps=padding, u=u)
    edges[:, 0], edges[:, -1] = 0.0, 1.0
    return edges


@dataclass
class ProposalSamples:
    """The radiance field's samples of a batch of rays and the proposal histograms that placed them."""

    t_edges: torch.Tensor  # (R, K + 1) the final partition of each ray, in t
    s_edges: torch.Tensor  # (R, K + 1) the same in s
    histograms: list[tuple[torch.Tensor, torch.Tensor]]  # per proposal network: (s edges (R, M + 1), weights (R, M))

    @functools.cached_property
    def samples(self) -> PackedSamples:
        """The K samples per ray, packed (for the packed renderer; dense inference reads `t_edges`)."""
        return packed_from_edges(self.t_edges)

    @property
    def t_mids(self) -> torch.Tensor:
        """(R, K) midpoints in t, as the packed samples' `t_mids`."""
        return (self.t_edges[:, :-1] + self.t_edges[:, 1:]) * 0.5

    @property
    def t_deltas(self) -> torch.Tensor:
        """(R, K) interval lengths in t, as the packed samples' `deltas`."""
        return self.t_edges[:, 1:] - self.t_edges[:, :-1]

    @property
    def s_mids(self) -> torch.Tensor:
        """(R K,) midpoints in s of the packed samples."""
        return (0.5 * (self.s_edges[:, 1:] + self.s_edges[:, :-1])).reshape(-1)

    @property
    def s_deltas(self) -> torch.Tensor:
        """(R K,) lengths in s of the packed samples."""
        return (self.s_edges[:, 1:] - self.s_edges[:, :-1]).reshape(-1)


class ProposalSampler(nn.Module):
    """One proposal density network per resampling round (`ProposalDensity`, finest resolution
    `n_max[i]` over the unit cube), evaluated at `n_samples[i]` samples per ray."""

    def __init__(self, n_samples: tuple[int, ...] = (64, 32), n_max: tuple[int, ...] = (128, 256),
                 n_levels: int = 5, log2_T: int = 17, hidden: int = 16, padding: float = 1e-3,
                 domain_scale: float = 1.0, contracted: bool = False):
        super().__init__()
        if not n_samples or len(n_samples) != len(n_max) or min(n_samples) < 2:
            raise ValueError(f"ProposalSampler: need one n_max per round and >= 2 samples each, got "
                             f"n_samples {n_samples}, n_max {n_max}")
        self.n_samples = tuple(n_samples)
        self.padding = padding
        self.networks = nn.ModuleList(
            ProposalDensity(n_levels=n_levels, log2_T=log2_T, n_max=domain_resolution(m, domain_scale, contracted),
                            hidden=hidden, domain_scale=domain_scale, contracted=contracted) for m in n_max)

    def forward(self, origins: torch.Tensor, dirs: torch.Tensor, spacing: Spacing, n_final: int,
                generator: torch.Generator | RowShare | None = None, first_weights: torch.Tensor | None = None,
                n_samples: tuple[int, ...] | None = None, anneal: float = 1.0) -> ProposalSamples:
        """`n_final` samples per ray of rays x = o + t d (t in `spacing`); with `generator` (training)
        the partitions are jittered and the proposal weights keep their gradients. `first_weights`
        (R, n_samples[0]) (inference): the first network's histogram over the uniform partition,
        given instead of evaluated (e.g. shared by neighbouring pixels, `first_histogram`).
        `n_samples`: each network's samples per ray, if not the trained ones (inference). `anneal`
        in [0, 1]: the next partition follows the histograms raised to this power (nerfacto's
        annealing: 0 samples uniformly in s, 1 follows the proposals; the interlevel loss sees the
        histograms themselves)."""
        n_samples = self._counts(n_samples)
        n_rays = origins.shape[0]
        s_edges = _uniform_edges(n_rays, n_samples[0], generator, origins.device)
        histograms = []
        for i, network in enumerate(self.networks):
            if i == 0 and first_weights is not None:
                weights = first_weights
            else:
                weights = _histogram(network, origins, dirs, spacing, s_edges)
            histograms.append((s_edges, weights))
            n_next = n_samples[i + 1] if i + 1 < len(n_samples) else n_final
            follow = weights.detach() if anneal >= 1.0 else weights.detach().clamp_min(0.0).pow(anneal)
            s_edges = _quantile_edges(s_edges, follow, n_next, self.padding, generator)
        return ProposalSamples(spacing.to_t(s_edges), s_edges, histograms)

    @torch.no_grad()
    def first_histogram(self, origins: torch.Tensor, dirs: torch.Tensor, spacing: Spacing,
                        n_samples: tuple[int, ...] | None = None) -> torch.Tensor:
        """(R, n_samples[0]) the first network's weights over the uniform partition of s (inference)."""
        s_edges = _uniform_edges(origins.shape[0], self._counts(n_samples)[0], None, origins.device)
        return _histogram(self.networks[0], origins, dirs, spacing, s_edges)

    def _counts(self, n_samples: tuple[int, ...] | None) -> tuple[int, ...]:
        if n_samples is None:
            return self.n_samples
        if len(n_samples) != len(self.networks) or min(n_samples) < 2:
            raise ValueError(f"ProposalSampler: need >= 2 samples for each of {len(self.networks)} networks, "
                             f"got {tuple(n_samples)}")
        return tuple(n_samples)


def anneal_factor(step: int, steps: int, slope: float = 10.0) -> float:
    """nerfacto's schedule of the proposal annealing exponent: b x / ((b - 1) x + 1) of the
    fraction x = step / steps of its span (1 from `steps` on, and always with steps = 0)."""
    if steps <= 0:
        return 1.0
    x = min(max(step / steps, 0.0), 1.0)
    return slope * x / ((slope - 1.0) * x + 1.0)


def _histogram(network: ProposalDensity, origins: torch.Tensor, dirs: torch.Tensor, spacing: Spacing,
               s_edges: torch.Tensor) -> torch.Tensor:
    """(R, M) a proposal network's weights over the partition `s_edges` (R, M + 1) of each ray."""
    t_edges = spacing.to_t(s_edges)
    t_mids = 0.5 * (t_edges[:, 1:] + t_edges[:, :-1])
    points = origins[:, None, :] + dirs[:, None, :] * t_mids[..., None]
    sigma = network(points.reshape(-1, 3)).reshape(t_mids.shape)
    return dense_weights(sigma, t_edges[:, 1:] - t_edges[:, :-1])


def _outer_bound(s_final: torch.Tensor, s_proposal: torch.Tensor, w_proposal: torch.Tensor) -> torch.Tensor:
    """(R, K) the proposal weight summed over every proposal interval that overlaps each final
    interval (mip-NeRF 360's `outer` measure)."""
    cumulative = torch.cat([torch.zeros_like(w_proposal[:, :1]), torch.cumsum(w_proposal, dim=-1)], dim=-1)
    last = s_proposal.shape[1] - 1
    lo = (torch.searchsorted(s_proposal.contiguous(), s_final[:, :-1].contiguous(), right=True) - 1).clamp(0, last)
    hi = torch.searchsorted(s_proposal.contiguous(), s_final[:, 1:].contiguous(), right=False).clamp(0, last)
    return torch.gather(cumulative, 1, hi) - torch.gather(cumulative, 1, lo)


def interlevel_loss(s_final: torch.Tensor, weights: torch.Tensor,
                    histograms: list[tuple[torch.Tensor, torch.Tensor]], eps: float = 1e-7) -> torch.Tensor:
    """mip-NeRF 360's proposal loss (eq. 13), summed over the proposal networks and averaged over
    rays: sum_k max(0, w_k - bound_k)^2 / (w_k + eps) with the final weights `weights` (R, K)
    detached, so that only the proposal networks learn from it."""
    weights = weights.detach()
    loss = weights.new_zeros(())
    for s_proposal, w_proposal in histograms:
        bound = _outer_bound(s_final.detach(), s_proposal.detach(), w_proposal)
        loss = loss + (torch.clamp(weights - bound, min=0.0).square() / (weights + eps)).sum(dim=-1).mean()
    return loss

