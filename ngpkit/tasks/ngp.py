"""Instant-NGP for radiance fields (Müller et al. 2022; docs/design.md, "Instant-NGP").

The scene is normalised into the unit cube (`ngpkit.data.normalize.unit_cube_normalization`:
an object in [-1.5, 1.5]^3 becomes x / 3 + 0.5; scenes that state a larger extent get one occupancy cascade
per power of two of it). Forward-facing scenes are bounded by the box of the training frusta, or with `rays.ndc`
marched in NeRF's NDC (`ngpkit.tasks.ngp_rays`; docs/design.md, "Scene kinds in Instant-NGP").
Each step draws a batch of rays, lets the sampling strategy place their samples (the occupancy
grid for objects, proposal networks for real captures: `ngpkit.tasks.ngp_sampling`), renders
them with the packed renderer, and takes an L2 loss against the pixels under the scene's
background rule (a random colour per ray for RGBA data by default), plus the strategy's own
loss. The ray count adapts each step toward a target number of samples.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch.profiler import record_function

from ngpkit.cameras.refinement import PoseRefinement
from ngpkit.data.background import render_color, training_colors, training_targets
from ngpkit.data.error_map import ErrorMapSampler
from ngpkit.data.normalize import surround_extent
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.distributed import Comm, shard_dataclass
from ngpkit.errors import NgpError
from ngpkit.fields.appearance import HELD_OUT, AppearanceEmbedding, appearance_dim_for
from ngpkit.fields.ngp import GeometryRows, NgpField, domain_resolution
from ngpkit.metrics import mse_to_psnr
from ngpkit.ops.mlp import resolve_precision
from ngpkit.render.gradient_scaling import near_camera_scale, scale_gradient
from ngpkit.render.losses import distortion_loss
from ngpkit.render.packed import render_packed
from ngpkit.render.shading import color_by_ray
from ngpkit.tasks.config import budget_decay
from ngpkit.tasks.ngp_config import PRESETS, SAVED_RUN_DEFAULTS, NgpConfig, NgpModel, NgpOptim, NgpRays
from ngpkit.tasks.ngp_rays import NdcRays, SceneFrameRays
from ngpkit.tasks.ngp_sampling import Drawn, SamplingContext, Shading
from ngpkit.tasks.ngp_samplings import settled, strategy_for
from ngpkit.tasks.ngp_saved import upgrade_saved_config as upgrade_saved_layout
from ngpkit.tasks.protocol import StepOutput
from ngpkit.tasks.radiance import RadianceTask
from ngpkit.volume import RenderOutput, packed_weights

# the method's module (ngpkit.tasks.registry) offers its configuration beside the task
__all__ = ["PRESETS", "SAVED_RUN_DEFAULTS", "NgpConfig", "NgpModel", "NgpOptim", "NgpRays", "NgpTask",
           "n_cascades_for", "settle_config", "upgrade_saved_layout", "uses_ndc"]


NEAR_GRADIENT_DISTANCE = 1.0  # unbounded scenes' default regularize.near_gradient_distance (the subject cube's side)


def uses_ndc(scene: Scene, ndc: bool = False) -> bool:
    """Whether Instant-NGP marches `scene` in NDC (`NgpRays.ndc`, forward-facing scenes only)."""
    if ndc and not scene.forward_facing:
        raise NgpError(f"{scene.root}: rays.ndc applies to forward-facing scenes only (this one is {scene.kind})")
    return bool(ndc)


def settle_config(config: NgpConfig, scene: Scene) -> NgpConfig:
    """`config` with `sampler:auto` replaced by the strategy `scene`'s kind calls for (its
    defaults), so that the run's config.json says how it was sampled and takes that strategy's
    render-time settings."""
    return dataclasses.replace(config, sampler=settled(config.sampler, scene))


def n_cascades_for(scene: Scene, ndc: bool = False) -> int:
    """One cascade per power of two of the scene's extent (cascade 0 is the unit cube): the stated
    one (`Scene.extent_scale`), else for a subject in real surroundings what holds the cameras
    and the far bounds (`surround_extent`, up to 16), else 1; 1 for forward-facing scenes (NDC
    is bounded)."""
    if uses_ndc(scene, ndc):
        return 1
    extent = scene.extent_scale
    if extent is None and scene.kind == "unbounded":
        extent = surround_extent(scene, np.array([[0.0] * 3, [1.0] * 3]))
    return max(1, int(math.ceil(math.log2(max(extent or 1.0, 1.0)))) + 1)


class NgpTask(RadianceTask):
    """Instant-NGP composed: the field (with appearance codes and pose corrections where asked),
    the frame its rays are marched in (`ngpkit.tasks.ngp_rays`), the sampling strategy that places
    their samples (`ngpkit.tasks.ngp_sampling`), and the packed renderer."""

    def __init__(self, scene: Scene, config: NgpConfig, device: torch.device, comm: Comm | None = None):
        super().__init__(scene, device, normalize_dirs=True)
        self.config = config = settle_config(config, scene)  # `sampler:auto`: the strategy the scene's kind calls for
        self.comm = comm if comm is not None else Comm()  # data-parallel workers: each takes its share of the batch
        model, rays, regularize = config.model, config.rays, config.regularize
        self.target_samples = rays.target_samples or (2**18 if device.type == "cuda" else 2**16)
        # constant steps inside an object's box; steps growing with distance in real surroundings
        self.distortion = regularize.distortion if regularize.distortion is not None else (
            0.0 if scene.kind == "object" else 1e-3)
        self.ndc = uses_ndc(scene, rays.ndc)
        self.near_gradient_distance = regularize.near_gradient_distance \
            if regularize.near_gradient_distance is not None \
            else (NEAR_GRADIENT_DISTANCE if scene.kind == "unbounded" else 0.0)
        if self.ndc and regularize.near_gradient_distance:
            raise NgpError(f"{scene.root}: regularize.near_gradient_distance applies to rays marched in the scene "
                           "frame (not NDC)")
        if self.ndc:
            self.near_gradient_distance = 0.0  # NDC's t is not a distance from the camera
        self.n_cascades = n_cascades = n_cascades_for(scene, rays.ndc)
        if model.contraction and scene.kind != "unbounded":
            raise NgpError(f"{scene.root}: model.contraction applies to unbounded scenes (this one is {scene.kind})")
        domain_scale, contracted = 2 ** (n_cascades - 1), model.contraction
        self.field = NgpField(encoding=model.encoding, n_levels=model.n_levels, n_features=model.n_features,
                              log2_T=model.log2_T, n_min=model.n_min,
                              n_max=domain_resolution(model.n_max, domain_scale, contracted),
                              hidden=model.hidden, density_layers=model.density_layers,
                              color_layers=model.color_layers, freq_bands=model.freq_bands,
                              appearance_dim=appearance_dim_for(scene.kind, model.appearance_dim),
                              domain_scale=domain_scale, contracted=contracted,
                              table_precision=model.table_precision).to(device)
        self.appearance = AppearanceEmbedding(scene.train_indices(), self.field.appearance_dim).to(device) \
            if self.field.appearance_dim else None  # one vector per training image
        refine = model.pose_refine if model.pose_refine is not None else False
        if refine and self.ndc:
            raise NgpError(f"{scene.root}: model.pose_refine corrects rays in the scene frame, not in NDC "
                           "(set rays.ndc=false)")
        self.pose_refinement = PoseRefinement(scene.train_indices()).to(device) if refine else None
        self.field.set_precision(resolve_precision(model.precision, device))
        center, half = torch.tensor([0.5] * 3), torch.tensor([0.5] * 3) * 2 ** (n_cascades - 1)
        self.box = ((center - half).float(), (center + half).float())  # the outermost cascade
        self.rays = NdcRays(scene, self.box) if self.ndc else SceneFrameRays(self.box)
        self.sampling = strategy_for(config.sampler)(SamplingContext(scene, config.sampler, self.field, device,
                                                                     self.comm, n_cascades, contracted, self.ndc,
                                                                     self.box))
        self.chunk = self.sampling.chunk
        self.pixel_sampler = PixelSampler(scene, "train", device="cpu") if scene.images else None
        # `rays.error_map`: pixels drawn where the training views are not fitted yet (Instant-NGP's official rule)
        self.error_map = ErrorMapSampler(self.require_pixel_sampler(), self.comm.sum_tensor, rays.error_map_window) \
            if rays.error_map else None
        self.n_rays = rays.initial_rays or max(self.target_samples // 512, rays.min_rays)

    # --- protocol -------------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        tables, mlp = self.sampling.parameters_by_kind()
        mlp = list(self.field.density_mlp.parameters()) + list(self.field.color_mlp.parameters()) + mlp
        tables = list(self.field.encoding.parameters()) + tables
        optim = self.config.optim
        return [{"params": tables, "weight_decay": 0.0, **({"lazy": True} if optim.lazy_tables else {})},
                {"params": mlp, "weight_decay": optim.weight_decay}] + \
            ([{"params": [self.appearance.codes], "weight_decay": 0.0}] if self.appearance is not None else []) + \
            ([{"params": [self.pose_refinement.delta], "weight_decay": 0.0, "lr_scale": optim.pose_lr / optim.lr}]
             if self.pose_refinement is not None else [])

    def lr_factor(self, step: int, progress: float) -> float:
        optim = self.config.optim
        factor = 1.0 if step < optim.decay_start else \
            optim.decay_factor ** ((step - optim.decay_start) // optim.decay_every + 1)
        if self.config.loop.max_minutes:
            factor *= budget_decay(progress, optim.budget_decay_start, optim.budget_decay_final)
        return factor

    def after_step(self, step: int, generator: torch.Generator) -> None:
        self.sampling.after_step(step)

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "domain_scale": self.field.domain_scale, "n_rays": self.n_rays,
                **self.sampling.state(),
                **({"error_map": self.error_map.state()} if self.error_map is not None else {}),
                **({"appearance": self.appearance.state_dict()} if self.appearance is not None else {}),
                **({"pose_refinement": self.pose_refinement.state_dict()} if self.pose_refinement is not None else {})}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        # runs from before the field encoded the whole cascaded box read the unit cube's features (clamped)
        self.field.domain_scale = float(state.get("domain_scale", 1.0))
        if self.appearance is not None:
            self.appearance.load_state_dict(state["appearance"])
        if self.pose_refinement is not None:
            self.pose_refinement.load_state_dict(state["pose_refinement"])
        self.sampling.load(state)
        if self.error_map is not None:
            self.error_map.load(state["error_map"])
        self.n_rays = int(state["n_rays"])

    # --- the field ------------------------------------------------------------------------
    @property
    def appearance_protocol(self) -> str | None:
        """What held-out views are rendered with (reported in the eval JSON)."""
        return HELD_OUT if self.appearance is not None else None

    def _field_fn(self, points: torch.Tensor, dirs: torch.Tensor, appearance: torch.Tensor | None = None,
                  precomputed: GeometryRows | None = None):
        """The field at points; with embeddings, `appearance` per point (default: the held-out one);
        `precomputed`: the geometry rows of these points (`NgpField.geometry`)."""
        if self.appearance is not None and appearance is None:
            appearance = self.appearance.held_out(points.shape[0])
        return self.field(points.to(self.device), dirs.to(self.device), appearance, precomputed)

    def _training_field_fn(self, views: torch.Tensor, drawn: Drawn):
        """The field for a training batch's samples `drawn`: each sample sees its ray's image's
        embedding, the geometry rows the strategy computed are taken instead of computed again,
        and with `near_gradient_distance` its outputs' gradients are scaled by min(1, (t / d)^2)
        (`ngpkit.render.gradient_scaling`: fewer floaters in front of the training cameras)."""
        samples = drawn.samples
        codes = self.appearance.for_samples(views, samples.ray_indices) if self.appearance is not None else None
        scale = near_camera_scale(samples.t_mids.to(self.device), self.near_gradient_distance) \
            if self.near_gradient_distance else None

        def field_fn(points, dirs):
            sigma, rgb = self._field_fn(points, dirs, codes, drawn.geometry)
            if scale is None:
                return sigma, rgb
            return scale_gradient(sigma.reshape(-1), scale), scale_gradient(rgb, scale)

        return field_fn

    def _geometry_fn(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sigma, features = self.field.geometry(points.to(self.device))
        return sigma.float().cpu(), features

    def _color_fn(self, features: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        appearance = self.appearance.held_out(features.shape[0]) if self.appearance is not None else None
        return self.field.color(features, dirs.to(self.device), appearance).cpu()

    def _held_out_vector(self) -> torch.Tensor | None:
        """The one appearance vector inference renders with (None without embeddings)."""
        return self.appearance.held_out(1)[0] if self.appearance is not None else None

    def _color_by_ray_fn(self, features: torch.Tensor, ray_dirs: torch.Tensor, ray_of: torch.Tensor) -> torch.Tensor:
        return color_by_ray(self.field, features, ray_dirs.to(self.device), ray_of.to(self.device),
                            self._held_out_vector()).cpu()

    @property
    def shading(self) -> Shading:
        """The field as inference renders it (held-out appearance)."""
        return Shading(self._field_fn, self._geometry_fn, self._color_fn, self._color_by_ray_fn,
                       self._held_out_vector())

    @torch.no_grad()
    def query(self, points: torch.Tensor, dirs: torch.Tensor):
        """Density and colour at method-frame points (for NDC, density per unit of the NDC cube,
        zero before the near plane)."""
        grid_points, seen = self.rays.grid_points(points.cpu())
        sigma, rgb = self._field_fn(grid_points, dirs)
        return sigma.float().cpu() * seen, rgb.float().cpu()

    # --- rendering ------------------------------------------------------------------------
    @property
    def cut_options(self) -> dict | None:
        return {"cut_at_far": True} if self.rays.metric else None  # NDC's t is no distance

    @torch.no_grad()
    def render_rays(self, origins, dirs, near, far, cut_at_far: bool = False, **options) -> RenderOutput:
        """Inference by the sampling strategy (`options`: what its `camera_renderer` computed for
        the whole image). Rays end where they leave the grid's box, or with `cut_at_far` at `far`
        if that is sooner (in the scene frame; the floater report, `near_weight_share`)."""
        world_o, world_d = origins.cpu(), dirs.cpu()
        rays = self.rays.march(world_o, world_d, torch.as_tensor(near).cpu())
        if cut_at_far:
            if not self.rays.metric:
                raise NgpError("render_rays: cut_at_far is for rays marched in the scene frame, not NDC")
            rays.t_far = torch.maximum(torch.minimum(rays.t_far, torch.as_tensor(far).cpu().to(rays.t_far)),
                                       rays.t_near)
        background = torch.tensor(render_color(self.scene.background))
        out = self.sampling.render(rays, background, self.shading, **options)
        depth = self.rays.distance_depth(out.depth, out.opacity, world_o, world_d)
        return RenderOutput(rgb=out.rgb, depth=depth, opacity=out.opacity)

    @torch.no_grad()
    def render_camera(self, cameras, index: int, near: float, far: float) -> dict[str, np.ndarray]:
        """A whole image, with the strategy's own chunk renderer where it shares work between
        pixels (`Sampling.camera_renderer`)."""
        renderer = self.sampling.camera_renderer(self, cameras, index, near)
        if renderer is None:
            return super().render_camera(cameras, index, near, far)
        return self.render_camera_with(renderer, cameras, index, near, far)

    # --- training -------------------------------------------------------------------------
    def targets(self, batch, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(target colours, background colour per ray) of a training batch: RGBA pixels over a
        random colour per ray when `random_background` (so the model learns alpha), else by the
        scene's background rule (ngpkit.data.background)."""
        bg = training_colors(self.scene.background, len(batch), generator, self.config.rays.random_background,
                             self.device)
        return training_targets(batch.rgba.to(self.device), self.scene.background, bg), bg

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        # The named ranges mark the stages for `ngp bench ngp DATA --profile` (free without a profiler).
        limits = self.config.rays
        with record_function("sample rays"):
            pixels = self.error_map or self.require_pixel_sampler()
            batch = pixels.sample(self.n_rays, generator, jitter=limits.pixel_jitter)
            jitter = torch.rand(len(batch), generator=generator)
            target, bg = self.targets(batch, generator)  # the same draws, in the same order, as at their use
        n_global = len(batch)
        if self.comm.distributed:  # every worker draws the global batch (one random stream) and keeps its share
            part = self.comm.shard(n_global)
            batch, jitter, target, bg = shard_dataclass(batch, part), jitter[part], target[part], bg[part]
        if self.pose_refinement is None:
            rays = self.rays.march(batch.origins, batch.directions, batch.near)
            render_o, render_d = rays.origins, rays.dirs  # what the differentiable pass renders from
        else:  # corrected rays (scene frame); the sampler sees them without gradients
            render_o, render_d = self.pose_refinement(batch.view, batch.origins.to(self.device),
                                                      batch.directions.to(self.device))
            rays = self.rays.march(render_o.detach().cpu(), render_d.detach().cpu(), batch.near)
        # per-ray draws after the split: each worker its rays' numbers of the global batch's draw
        drawn = self.sampling.train_samples(rays, step, self.comm.row_share(generator, n_global), jitter)
        samples = drawn.samples
        with record_function("render"):
            packed = samples.to(self.device)
            out = render_packed(self._training_field_fn(batch.view, drawn), render_o.to(self.device),
                                render_d.to(self.device), packed, background=bg,
                                view_dirs=None if rays.view_dirs is None else rays.view_dirs.to(self.device))
        with record_function("loss"):
            squared = (out.rgb - target) ** 2
            mse_loss = torch.mean(squared)
            loss = mse_loss
            if self.error_map is not None:
                self.error_map.record(batch, squared.detach().mean(-1), rays=n_global)
            if self.distortion > 0 and packed.n_samples:
                weights = packed_weights(out.sigmas, packed.deltas, packed.ray_indices, packed.packed_info)
                mids, deltas = drawn.distortion_coords or (packed.t_mids, packed.deltas)
                loss = loss + self.distortion * distortion_loss(weights, mids, deltas,
                                                                packed.ray_indices, packed.packed_info).mean()
            own = self.sampling.loss(drawn, out.weights)
            if own is not None:
                loss = loss + own
            if self.pose_refinement is not None:
                loss = loss + self.pose_refinement.penalty(self.config.optim.pose_rotation_l2,
                                                           self.config.optim.pose_translation_l2)
        n_samples = samples.n_samples
        # Adapt the ray count toward the target sample count (the paper's batch-size rule), over all workers.
        total = self.comm.sum([n_samples], "summing sample counts")[0] if self.comm.distributed else n_samples
        per_ray = max(total / max(n_global, 1), 1.0)
        self.n_rays = int(min(max(self.target_samples / per_ray, limits.min_rays), limits.max_rays))
        mse = float(mse_loss.detach())
        return StepOutput(loss=loss, log={"psnr": mse_to_psnr(max(mse, 1e-10)), "rays": n_global,
                                          "samples_per_ray": per_ray, "marched_per_ray": drawn.marched / max(len(rays), 1),
                                          **self.sampling.log()},
                          rays=len(rays), samples=n_samples)
