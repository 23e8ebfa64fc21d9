"""Instant-NGP's own sampling: march the cascaded occupancy grid (`ngpkit.samplers.occupancy`),
updated from the field's densities every `sampler.update_every` steps; optionally compacted to
the samples that matter (`sampler.compact`), and rendered in rounds that retire opaque rays.
Its settings: `GridSamplerConfig` (`sampler:grid` on the command line)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, ClassVar

import torch
from torch.profiler import record_function

from ngpkit.cameras import ray_aabb
from ngpkit.distributed import RowShare
from ngpkit.fields.ngp import GeometryRows, NgpField
from ngpkit.ops.raymarch import Marched
from ngpkit.render.fused_rounds import render_rounds_fused, renders_fused
from ngpkit.render.packed import SplitField
from ngpkit.render.rounds import render_rounds, visible_samples_in_rounds
from ngpkit.samplers.occupancy import OccupancyGrid
from ngpkit.tasks.ngp_rays import MarchedRays
from ngpkit.tasks.ngp_sampling import Drawn, Sampling, SamplingContext, Shading
from ngpkit.tasks.validation import at_least, between, fraction
from ngpkit.volume import RenderOutput


@dataclass
class GridRenderConfig:
    """Render-time settings of the occupancy grid (a trained run takes them: `ngp render RUN --set
    sampler.render.alpha_threshold=...`)."""

    alpha_threshold: Annotated[float | None, between(0, 1, open_high=True)] = None
    """Drop samples whose alpha is below this before shading (0: only those behind an opaque
    point, which changes no pixel by more than 1e-4). None: the threshold training compacted with
    at its last step (the samples it was trained on; lego: +0.04 dB and 0.8x the frame time of
    0), 0 without compaction (fern's surfaces are many faint samples: 1e-2 costs 7.5 dB there)."""
    grid_threshold: Annotated[float | None, at_least(0)] = None
    """March only the cells whose density x step exceeds this (the occupancy rule at another
    threshold than `sampler.threshold`). None: 0.05 where training compacts (lego: -0.013 dB on 5
    val views for 0.8x the frame time; 0.1: -0.028 dB, 0.75x), else `sampler.threshold`."""
    fused: bool = True
    """Render the rounds in one native call (`ngpkit.render.fused_rounds`, rounds of at most 4
    samples a ray) where the field allows it (a float32 hash grid and MLPs, no contraction, the
    native kernels built); False: the rounds in Python (`render_rounds`, its reference, rounds of
    at most 16). Lego: pixels within 4.1e-3, the same PSNR to 1e-4 dB, about 0.8x the frame time."""


@dataclass
class GridSamplerConfig:
    """March the cascaded occupancy grid (Instant-NGP's own sampling)."""

    strategy: ClassVar[str] = "grid"
    compact: bool | None = None
    """Two-pass training march: densities of every marched sample without gradients, then the
    differentiable pass on the samples that matter only (alpha and transmittance thresholds).
    None: on for object scenes (lego 3 min: +1 dB), off for real captures (fern 3 min: 21.0 dB
    off, 19.5 on)."""
    compact_round: Annotated[int, at_least(1)] = 16
    """Training with compact marches in rounds of this many samples per ray and stops a ray once
    it is opaque (on a trained lego grid 71 % of the one-pass march lies behind opaque points)."""
    alpha_threshold: Annotated[float, between(0, 1, open_high=True)] = 1e-2
    """Training: drop samples whose alpha is below this or below the mean alpha of the marched
    samples, whichever is smaller (with compact), from the end of the grid's warm-up on (at
    initialisation every alpha is about 2e-3: a fixed 1e-2 could drop every sample for good)."""
    resolution: Annotated[int, at_least(1)] = 128
    """Occupancy-grid cells per axis and cascade."""
    update_every: Annotated[int, at_least(1)] = 16
    """Update the occupancy grid every this many steps."""
    warmup: Annotated[int, at_least(0)] = 256
    """Steps during which every cell is updated."""
    update_fraction: Annotated[float, between(0, 1, open_low=True)] = 0.25
    """After the warm-up, each update evaluates this fraction of the cells uniformly at random
    plus as many random occupied ones (Instant-NGP: 1/4)."""
    decay: Annotated[float, fraction()] = 0.95
    """EMA decay of the cells' densities."""
    threshold: Annotated[float, at_least(0)] = 0.01
    """A cell is occupied if density x step > this."""
    cone_angle: Annotated[float | None, at_least(0)] = None
    """Step growth with distance; None: 0 for object scenes, 1/256 otherwise."""
    max_samples_per_ray: Annotated[int, at_least(1)] = 1024
    """Cap on samples per ray."""
    render: GridRenderConfig = field(default_factory=GridRenderConfig)


class GridSampling(Sampling):
    name = "grid"
    config_cls = GridSamplerConfig
    description = "occupancy-grid marching"
    # Rays per rendering chunk: with render_rounds' 2^18 samples a round, each ray first marches
    # 4 samples (most rays of an object end within a few), not 32 of which most lie behind the
    # surface; memory stays bounded by the round.
    chunk = 1 << 16

    def __init__(self, context: SamplingContext):
        super().__init__(context)
        scene, config = context.scene, context.config
        self.compact = config.compact if config.compact is not None else scene.kind == "object"
        self.trained_alpha_threshold = 0.0  # what the last training step compacted with (see _march_visible)
        self.cone_angle = config.cone_angle if config.cone_angle is not None else (
            0.0 if scene.kind == "object" or context.ndc else 1 / 256)
        self.grid = OccupancyGrid(torch.tensor([[0.0] * 3, [1.0] * 3]), n_cascades=context.n_cascades,
                                  resolution=config.resolution, decay=config.decay,
                                  threshold=config.threshold, warmup_steps=config.warmup,
                                  update_interval=config.update_every,
                                  samples_fraction=config.update_fraction)
        self.occupied = [1.0] * context.n_cascades  # occupied fraction per cascade, as of the last grid update

    # --- training -------------------------------------------------------------------------
    def train_samples(self, rays: MarchedRays, step: int, generator: torch.Generator | RowShare,
                      jitter: torch.Tensor) -> Drawn:
        if self.compact:
            return self._march_visible(step, rays, jitter)
        with record_function("march"):
            samples = self.march(rays.origins, rays.dirs, jitter, t_near=rays.t_near, t_far=rays.t_far).samples
        return Drawn(samples, samples.n_samples)

    def after_step(self, step: int) -> None:
        if step % self.grid.update_interval:
            return
        field, device = self.context.field, self.context.device
        with torch.no_grad():  # computed on rank 0, marched by every worker (ngpkit.distributed)
            self.context.comm.on_main_then_broadcast(
                lambda: self.grid.update(step, lambda x: field.density(x.to(device)).float().cpu()),
                self.grid, "occupancy-grid broadcast")
            self.occupied = self.grid.cascade_occupancy()  # logged: how much of each cascade the march visits

    def log(self) -> dict:
        return {"occupied": self.occupied, **({"alpha_threshold": self.trained_alpha_threshold} if self.compact else {})}

    def state(self) -> dict:
        return {"grid": self.grid.state_dict(), "alpha_threshold": self.trained_alpha_threshold}

    def load(self, state: dict) -> None:
        self.grid.load_state_dict(state["grid"])
        # checkpoints from before the mean clamp compacted with the fixed threshold
        self.trained_alpha_threshold = float(state.get("alpha_threshold", self.context.config.alpha_threshold))

    def march(self, origins, dirs, jitter=None, max_samples_per_ray=None, t_near=None, t_far=None,
              threshold=None) -> Marched:
        """The grid's march of rays (`OccupancyGrid.march`), by default over the grid's box."""
        if t_near is None:
            t_near, t_far, _ = ray_aabb(origins, dirs, *self.context.box)
        return self.grid.march(origins, dirs, t_near, t_far, cone_angle=self.cone_angle, jitter=jitter,
                               max_samples_per_ray=max_samples_per_ray or self.context.config.max_samples_per_ray,
                               threshold=threshold)

    def _march_visible(self, step: int, rays: MarchedRays, jitter) -> Drawn:
        """The samples the differentiable pass sees of a training batch (and the marched count):
        marched in rounds that stop at opaque points (`visible_samples_in_rounds`), then all of
        them during the grid's warm-up, else those visible at alpha >= min(alpha_threshold, the
        mean alpha of the marched samples over all workers). The clamp, like the occupancy grid's,
        keeps the denser samples while every density is still small, where a fixed threshold could
        drop them all and stop training; on lego the mean is far above 1e-2 after the warm-up.
        The density pass's encodings and density-MLP outputs of the visible samples go with them
        (`Drawn.geometry`), so that the differentiable pass does not compute them again."""
        config, comm = self.context.config, self.context.comm
        field, device = self.context.field, self.context.device

        def march_fn(o, d, tn, tf, k, j):
            with record_function("march"):
                return self.march(o, d, j, max_samples_per_ray=k, t_near=tn, t_far=tf)

        parts: list[GeometryRows] = []

        def density_fn(points):
            with record_function("density pass"):
                sigma, rows = field.geometry_rows(points.to(device))
                if rows is not None:
                    parts.append(rows)
                return sigma.float().cpu()

        def threshold(alpha: torch.Tensor) -> float:
            if step < config.warmup:
                value = 0.0
            else:  # every worker gets here once per step (with no samples too): the sum is collective
                total, count = float(alpha.double().sum()), float(alpha.numel())
                if comm.distributed:
                    total, count = comm.sum([total, count], "summing alphas")
                value = min(config.alpha_threshold, total / count) if count else config.alpha_threshold
            self.trained_alpha_threshold = value
            return value

        with torch.no_grad():
            samples, marched, sources = visible_samples_in_rounds(
                march_fn, density_fn, rays.origins, rays.dirs, rays.t_near, rays.t_far, jitter=jitter,
                round_samples=config.compact_round, max_samples_per_ray=config.max_samples_per_ray,
                alpha_threshold=threshold)
            with record_function("density pass"):
                geometry = GeometryRows.gather(parts, sources) if parts and samples.n_samples else None
        return Drawn(samples, marched, geometry=geometry)

    # --- rendering ------------------------------------------------------------------------
    @property
    def render_alpha_threshold(self) -> float:
        """The alpha below which inference drops samples (`GridRenderConfig.alpha_threshold`)."""
        chosen = self.context.config.render.alpha_threshold
        if chosen is not None:
            return chosen
        return self.trained_alpha_threshold if self.compact else 0.0

    @property
    def render_grid_threshold(self) -> float:
        """The occupancy threshold inference marches with (`GridRenderConfig.grid_threshold`)."""
        config = self.context.config
        if config.render.grid_threshold is not None:
            return config.render.grid_threshold
        return 0.05 if self.compact else config.threshold

    @torch.no_grad()
    def render(self, rays: MarchedRays, background: torch.Tensor, shading: Shading, **options) -> RenderOutput:
        """Inference through the occupancy grid, in rounds (`render_rounds`, or in one native call,
        `render_rounds_fused`, which cuts the rays to the occupied cells itself)."""
        grid_threshold = self.render_grid_threshold
        config, field = self.context.config, self.context.field
        if config.render.fused and isinstance(field, NgpField) and renders_fused(field):
            box = self.grid.occupied_box()
            march = self.grid.march_tables(grid_threshold, self.cone_angle)
            t_far = rays.t_near if box is None else rays.t_far  # no occupied cell: nothing to march
            out = render_rounds_fused(field, march, rays.origins, rays.dirs, rays.t_near, t_far, background=background,
                                      appearance=shading.appearance, max_samples_per_ray=config.max_samples_per_ray,
                                      alpha_threshold=self.render_alpha_threshold, view_dirs=rays.view_dirs, box=box)
            return RenderOutput(rgb=out.rgb, depth=out.depth, opacity=out.opacity)
        t_near, t_far = self._clip_to_occupied(rays)

        def march_fn(o, d, tn, tf, k, j):
            return self.march(o, d, j, max_samples_per_ray=k, t_near=tn, t_far=tf, threshold=grid_threshold)

        split = SplitField(shading.geometry, shading.color, shading.color_by_ray)
        out = render_rounds(split, march_fn, rays.origins, rays.dirs, t_near, t_far, background=background,
                            max_samples_per_ray=self.context.config.max_samples_per_ray,
                            alpha_threshold=self.render_alpha_threshold, view_dirs=rays.view_dirs)
        return RenderOutput(rgb=out.rgb, depth=out.depth, opacity=out.opacity)

    def _clip_to_occupied(self, rays: MarchedRays) -> tuple[torch.Tensor, torch.Tensor]:
        """The marching intervals cut to the box of the occupied cells: the same samples (up to the
        lattice's start); rays that miss that box cost nothing (on a trained lego grid, whose stray
        occupied cells reach the box's faces, it is the whole box)."""
        t_near, t_far = rays.t_near, rays.t_far
        box = self.grid.occupied_box()
        if box is None:
            return t_near, t_near
        b_near, b_far, hit = ray_aabb(rays.origins, rays.dirs, box[0], box[1])
        t_near = torch.maximum(t_near, b_near)
        t_far = torch.where(hit, torch.minimum(t_far, b_far), t_near)
        return t_near, torch.maximum(t_far, t_near)
