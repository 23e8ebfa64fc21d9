"""Sampling by mip-NeRF 360's proposal networks (`ngpkit.samplers.proposal`): every ray gets the
same `sampler.field_samples` samples however much fog the scene holds; the networks learn from
the field's weights through the interlevel loss. Inference renders the fixed K samples per ray
densely, and a whole image shares the first network's histograms between neighbouring pixels.
Its settings: `ProposalSamplerConfig` (`sampler:proposal` on the command line)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Annotated, ClassVar

import torch
from torch.profiler import record_function

from ngpkit.cameras import generate_rays
from ngpkit.distributed import RowShare
from ngpkit.render.shading import render_intervals
from ngpkit.samplers.proposal import ProposalSampler, ProposalSamples, Spacing, anneal_factor, interlevel_loss
from ngpkit.tasks.ngp_rays import MarchedRays
from ngpkit.tasks.ngp_sampling import Drawn, Sampling, SamplingContext, Shading
from ngpkit.tasks.validation import Relation, at_least, between
from ngpkit.volume import RenderOutput


@dataclass
class ProposalRenderConfig:
    """Render-time settings of the proposal networks (a trained run takes them: `ngp render RUN
    --set sampler.render.field_samples=16`)."""

    stride: Annotated[int, at_least(1)] = 4
    """Rendering whole images: the first proposal network runs on every this-many-th pixel of each
    row and column, each pixel taking the maximum of the histograms at the corners of its cell
    (fern test views: 26.591 dB against 26.586 per pixel, for about a quarter less time); 1: every
    pixel."""
    samples: Annotated[tuple[int, ...] | None, at_least(2, each=True, min_len=1)] = None
    """Samples per ray of each proposal network; None: `sampler.samples`. Fewer render faster at
    some cost in quality (`field_samples`)."""
    field_samples: Annotated[int | None, at_least(1)] = None
    """The radiance field's samples per ray; None: `sampler.field_samples`. A 10-minute fern
    model's test views with (64, 32) / 32, (48, 24) / 24, (32, 16) / 16: 26.59 / 26.48 / 26.02 dB
    in 1 / 0.77 / 0.52 of the frame time (docs/measurements.md, "Render-time sample counts")."""


@dataclass
class ProposalSamplerConfig:
    """Place each ray's samples with mip-NeRF 360's proposal networks: `field_samples` samples on
    every ray however much semi-transparent fog the scene holds (fern 10 min: 26.56 dB with 32
    samples per ray against 24.34 with about 100 marched through the occupancy grid)."""

    strategy: ClassVar[str] = "proposal"
    samples: Annotated[tuple[int, ...], at_least(2, each=True, min_len=1)] = (64, 32)
    """Samples per ray of each proposal network (one small network per entry)."""
    n_max: Annotated[tuple[int, ...], at_least(1, each=True, min_len=1)] = (128, 256)
    """The finest hash-grid resolution of each proposal network."""
    field_samples: Annotated[int, at_least(1)] = 32
    """The radiance field's samples per ray."""
    min_near: Annotated[float, at_least(0)] = 0.2
    """Unbounded scenes: rays start at least this far from the camera, in units of the subject's
    cube: a camera inside the grid has a near bound of almost 0 (1e-3 of the box's diagonal),
    where the proposals let each view explain itself with floaters in front of it (a 1920x1080
    capture, 2 minutes at 1/4 resolution: 12.27 dB from that near bound, 22.86 from 0.2, 15.50
    with the occupancy grid)."""
    near_fraction: Annotated[float, between(0, 1, open_high=True)] = 0.5
    """Unbounded scenes: rays also start at least this fraction of the way from the camera to the
    subject's cube (the region of interest, the unit cube): a handheld capture looks at its
    subject across empty air, and the space right in front of each camera, seen by that camera
    alone, is where floaters grow (the fox, 2 minutes: 26.1 dB on held-out views at 1/4
    resolution with 0.5, 24.4 without, both with the near-camera gradient scaling). 0: off."""
    anneal_steps: Annotated[int, at_least(0)] = 0
    """Over the first this many steps, the samples follow the proposal histograms raised to a
    power rising from 0 (uniform in the ray coordinate) to 1 (nerfacto's annealing, slope 10;
    `ngpkit.samplers.proposal.anneal_factor`). 0: no annealing."""
    loss_weight: Annotated[float, at_least(0)] = 1.0
    """Weight of the interlevel loss that trains the proposal networks."""
    render: ProposalRenderConfig = field(default_factory=ProposalRenderConfig)
    relations: ClassVar[tuple[Relation, ...]] = (
        (("samples", "n_max"), lambda s: len(s.samples) == len(s.n_max),
         "samples {samples} and n_max {n_max} need one entry per proposal network"),
        (("render", "n_max"), lambda s: s.render.samples is None or len(s.render.samples) == len(s.n_max),
         "render.samples {render.samples} and n_max {n_max} need one entry per proposal network"),
    )


class ProposalSampling(Sampling):
    name = "proposal"
    config_cls = ProposalSamplerConfig
    description = "proposal sampling"
    chunk = 1 << 12  # rays per rendering chunk (a fixed 32 samples per ray): fern's fastest of 2^11..2^14

    def __init__(self, context: SamplingContext):
        super().__init__(context)
        scene, config = context.scene, context.config
        self.proposal = ProposalSampler(config.samples, config.n_max,
                                        domain_scale=context.domain_scale,
                                        contracted=context.contracted).to(context.device)
        # partitions: linear in the marched t for NDC (already linear in disparity) and objects; in
        # disparity from the near bound in the box of forward-facing frusta; for unbounded scenes
        # (cameras inside the grid, near bounds of almost 0) linear over the first unit and in
        # disparity beyond
        self.spacing = "linear" if context.ndc or scene.kind == "object" else \
            "disparity" if scene.kind == "forward-facing" else "piecewise"

    # --- training -------------------------------------------------------------------------
    def train_samples(self, rays: MarchedRays, step: int, generator: torch.Generator | RowShare,
                      jitter: torch.Tensor) -> Drawn:
        with record_function("proposal"):
            proposed = self.proposed(rays, generator, step=step)
        # the distortion loss measures in the normalised ray coordinate s, as mip-NeRF 360 (in t,
        # far intervals of an unbounded scene's background pay for their length)
        return Drawn(proposed.samples, sum(self.context.config.samples) * len(rays),
                     (proposed.s_mids, proposed.s_deltas), proposed)

    def loss(self, drawn: Drawn, weights: torch.Tensor) -> torch.Tensor:
        config, proposed = self.context.config, drawn.extra
        weights = weights.reshape(proposed.s_edges.shape[0], config.field_samples)
        return config.loss_weight * interlevel_loss(proposed.s_edges, weights, proposed.histograms)

    def parameters_by_kind(self):
        networks = self.proposal.networks
        return ([network.encoding.table for network in networks],
                [weight for network in networks for weight in network.mlp.parameters()])

    def state(self) -> dict:
        return {"proposal": self.proposal.state_dict()}

    def load(self, state: dict) -> None:
        self.proposal.load_state_dict(state["proposal"])

    def proposed(self, rays: MarchedRays, generator: torch.Generator | None = None,
                 first_weights: torch.Tensor | None = None, step: int | None = None) -> ProposalSamples:
        """The proposal networks' samples of marched rays: given a generator (training) jittered,
        with gradients, at the trained counts; else at `render_samples`. `first_weights`: the first
        network's histograms, given; `step` (training): the step, for the proposals' annealing
        (`sampler.anneal_steps`)."""
        device, config = self.context.device, self.context.config
        anneal = anneal_factor(step, config.anneal_steps) if step is not None else 1.0
        proposal_samples, samples_per_ray = (config.samples, config.field_samples) \
            if generator is not None else self.render_samples
        return self.proposal(rays.origins.to(device), rays.dirs.to(device), self.spacing_of(rays), samples_per_ray,
                             generator, first_weights, proposal_samples, anneal)

    def spacing_of(self, rays: MarchedRays) -> Spacing:
        """The proposal partition of marched rays; for unbounded scenes from at least
        `sampler.min_near`, and `sampler.near_fraction` of the way from each ray's origin to the
        subject's cube (the unit cube)."""
        t_near, t_far = rays.t_near, rays.t_far
        if self.context.scene.kind == "unbounded":
            config = self.context.config
            near = torch.full_like(t_near, config.min_near)
            if config.near_fraction:
                outside = ((rays.origins.to(t_near) - 0.5).abs() - 0.5).clamp_min(0.0)  # per axis, beyond the cube
                near = torch.maximum(near, config.near_fraction * outside.norm(dim=-1))
            t_near = torch.minimum(torch.maximum(t_near, near), t_far)
        device = self.context.device
        return Spacing(self.spacing, t_near.to(device), torch.maximum(t_far, t_near).to(device))

    # --- rendering ------------------------------------------------------------------------
    @property
    def render_samples(self) -> tuple[tuple[int, ...], int]:
        """(each proposal network's, the field's) samples per ray at inference: the trained counts
        unless `sampler.render.samples` / `sampler.render.field_samples` say otherwise."""
        config = self.context.config
        return (tuple(config.render.samples or config.samples), config.render.field_samples or config.field_samples)

    @torch.no_grad()
    def render(self, rays: MarchedRays, background: torch.Tensor, shading: Shading,
               first_weights: torch.Tensor | None = None) -> RenderOutput:
        """Every ray has the same K samples, so the field and compositing work on dense (R, K)
        tensors (no packing), and the view direction's encoding is computed once per ray;
        `first_weights`: the first network's histograms (`camera_renderer`)."""
        device = self.context.device
        proposed = self.proposed(rays, first_weights=first_weights)
        out = render_intervals(self.context.field, rays.origins.to(device), rays.dirs.to(device),
                               None if rays.view_dirs is None else rays.view_dirs.to(device),
                               proposed.t_mids, proposed.t_deltas, shading.appearance, background.to(device))
        return RenderOutput(rgb=out.rgb.cpu(), depth=out.depth.cpu(), opacity=out.opacity.cpu())

    def camera_renderer(self, task, cameras, index: int, near: float):
        """With `sampler.render.stride` s > 1, the first network is evaluated on every s-th
        pixel of each row and column only, and each pixel takes the maximum of the histograms at
        the corners of its s x s cell (`_render_shared_pixels`): an upper bound of what lies along
        any of those rays, which the later networks refine per pixel."""
        stride = self.context.config.render.stride
        if stride == 1:
            return None
        shared = self._coarse_first_histograms(task, cameras, index, near, stride)
        return functools.partial(self._render_shared_pixels, task, shared)

    def _coarse_first_histograms(self, task, cameras, index: int, near: float,
                                 stride: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rows, columns, n) the first proposal network's weights at every `stride`-th pixel and
        the last one of each row and column (the far corners of the last, partial cells), with the
        pixel-centre coordinates of those rows and columns."""

        def lattice(size: int) -> torch.Tensor:
            ticks = torch.arange(0, size, stride)
            return (ticks if int(ticks[-1]) == size - 1 else torch.cat([ticks, torch.tensor([size - 1])])).float() + 0.5

        width, height = int(cameras.width[index]), int(cameras.height[index])
        xs, ys = lattice(width), lattice(height)
        px, py = xs.repeat(len(ys)), ys.repeat_interleave(len(xs))
        device = self.context.device

        def chunk(sl: slice) -> torch.Tensor:
            o, d = generate_rays(cameras, index, px[sl], py[sl], normalize=task.normalize_dirs)
            rays = task.rays.march(o, d, torch.full((o.shape[0],), float(near)))
            return self.proposal.first_histogram(rays.origins.to(device), rays.dirs.to(device),
                                                 self.spacing_of(rays), self.render_samples[0])

        weights = task.map_chunks(chunk, px.numel())
        return torch.cat(weights).view(len(ys), len(xs), -1), ys, xs

    @staticmethod
    def _render_shared_pixels(task, shared: tuple[torch.Tensor, torch.Tensor, torch.Tensor], cameras, index: int,
                              px: torch.Tensor, py: torch.Tensor, near: float, far: float) -> RenderOutput:
        """A chunk of pixels whose first proposal histograms are the maxima over their cells' corners
        in `shared` (`_coarse_first_histograms`)."""
        coarse, ys, xs = shared
        # the lattice rows and columns at or before, and at or after, each pixel: its cell's corners
        r0, r1 = torch.searchsorted(ys, py, right=True) - 1, torch.searchsorted(ys, py)
        c0, c1 = torch.searchsorted(xs, px, right=True) - 1, torch.searchsorted(xs, px)
        first = torch.maximum(torch.maximum(coarse[r0, c0], coarse[r0, c1]), torch.maximum(coarse[r1, c0], coarse[r1, c1]))
        return task.render_pixels(cameras, index, px, py, near, far, first_weights=first)
