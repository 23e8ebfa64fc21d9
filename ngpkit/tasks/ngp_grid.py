"""Instant-NGP's own sampling: march the cascaded occupancy grid (`ngpkit.samplers.occupancy`),
updated from the field's densities every `sampler.grid_every` steps; optionally compacted to the
samples that matter (`sampler.compact`), and rendered in rounds that retire opaque rays."""

from __future__ import annotations

import torch
from torch.profiler import record_function

from ngpkit.cameras import ray_aabb
from ngpkit.distributed import RowShare
from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.render.packed import SplitField, render_rounds, visible_samples_in_rounds
from ngpkit.samplers.occupancy import OccupancyGrid
from ngpkit.tasks.ngp_rays import MarchedRays
from ngpkit.tasks.ngp_sampling import Drawn, Sampling, SamplingContext, Shading
from ngpkit.tasks.protocol import RenderOutput


class GridSampling(Sampling):
    name = "grid"
    description = "occupancy-grid marching"
    verb = "marches the occupancy grid"
    own_options = ("render_alpha_threshold", "render_grid_threshold", "compact")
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
                                  resolution=config.grid_resolution, decay=config.grid_decay,
                                  threshold=config.grid_threshold, warmup_steps=config.grid_warmup,
                                  update_interval=config.grid_every)
        self.occupied = [1.0] * context.n_cascades  # occupied fraction per cascade, as of the last grid update

    # --- training -------------------------------------------------------------------------
    def train_samples(self, rays: MarchedRays, step: int, generator: torch.Generator | RowShare,
                      jitter: torch.Tensor) -> Drawn:
        if self.compact:
            samples, marched = self._march_visible(step, rays, jitter)
        else:
            with record_function("march"):
                samples = self.march(rays.origins, rays.dirs, jitter, t_near=rays.t_near, t_far=rays.t_far)
            marched = samples.n_samples
        return Drawn(samples, marched)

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
              threshold=None) -> PackedSamples:
        """The grid's samples of rays (`OccupancyGrid.march`), by default over the grid's box."""
        if t_near is None:
            t_near, t_far, _ = ray_aabb(origins, dirs, *self.context.box)
        return self.grid.march(origins, dirs, t_near, t_far, cone_angle=self.cone_angle, jitter=jitter,
                               max_samples_per_ray=max_samples_per_ray or self.context.config.max_samples_per_ray,
                               threshold=threshold)

    def _march_visible(self, step: int, rays: MarchedRays, jitter) -> tuple[PackedSamples, int]:
        """(the samples the differentiable pass sees, the marched count) of a training batch:
        marched in rounds that stop at opaque points (`visible_samples_in_rounds`), then all of
        them during the grid's warm-up, else those visible at alpha >= min(alpha_threshold, the
        mean alpha of the marched samples over all workers). The clamp, like the occupancy grid's,
        keeps the denser samples while every density is still small, where a fixed threshold could
        drop them all and stop training; on lego the mean is far above 1e-2 after the warm-up."""
        config, comm = self.context.config, self.context.comm
        field, device = self.context.field, self.context.device

        def march_fn(o, d, tn, tf, k, j):
            with record_function("march"):
                return self.march(o, d, j, max_samples_per_ray=k, t_near=tn, t_far=tf)

        def density_fn(points):
            with record_function("density pass"):
                return field.density(points.to(device)).float().cpu()

        def threshold(alpha: torch.Tensor) -> float:
            if step < config.grid_warmup:
                value = 0.0
            else:  # every worker gets here once per step (with no samples too): the sum is collective
                total, count = float(alpha.double().sum()), float(alpha.numel())
                if comm.distributed:
                    total, count = comm.sum([total, count], "summing alphas")
                value = min(config.alpha_threshold, total / count) if count else config.alpha_threshold
            self.trained_alpha_threshold = value
            return value

        with torch.no_grad():
            return visible_samples_in_rounds(march_fn, density_fn, rays.origins, rays.dirs, rays.t_near, rays.t_far,
                                             jitter=jitter, round_samples=config.compact_round,
                                             max_samples_per_ray=config.max_samples_per_ray,
                                             alpha_threshold=threshold)

    # --- rendering ------------------------------------------------------------------------
    @property
    def render_alpha_threshold(self) -> float:
        """The alpha below which inference drops samples (see NgpSampler.render_alpha_threshold)."""
        chosen = self.context.config.render_alpha_threshold
        if chosen is not None:
            return chosen
        return self.trained_alpha_threshold if self.compact else 0.0

    @property
    def render_grid_threshold(self) -> float:
        """The occupancy threshold inference marches with (see NgpSampler.render_grid_threshold)."""
        config = self.context.config
        if config.render_grid_threshold is not None:
            return config.render_grid_threshold
        return 0.05 if self.compact else config.grid_threshold

    @torch.no_grad()
    def render(self, rays: MarchedRays, background: torch.Tensor, shading: Shading, **options) -> RenderOutput:
        """Inference through the occupancy grid, in rounds (`render_rounds`)."""
        t_near, t_far = self._clip_to_occupied(rays)
        grid_threshold = self.render_grid_threshold

        def march_fn(o, d, tn, tf, k):
            return self.march(o, d, max_samples_per_ray=k, t_near=tn, t_far=tf, threshold=grid_threshold)

        out = render_rounds(shading.field, march_fn, rays.origins, rays.dirs, t_near, t_far, background=background,
                            max_samples_per_ray=self.context.config.max_samples_per_ray,
                            alpha_threshold=self.render_alpha_threshold, view_dirs=rays.view_dirs,
                            split_field=SplitField(shading.geometry, shading.color))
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
