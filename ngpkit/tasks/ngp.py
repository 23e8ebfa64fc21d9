"""Instant-NGP for radiance fields (Müller et al. 2022; docs/design.md, "Instant-NGP").

The scene is normalised into the unit cube (`ngpkit.data.normalize.unit_cube_normalization`:
an object in [-1.5, 1.5]^3 becomes x / 3 + 0.5; scenes that state a larger extent get one occupancy cascade
per power of two of it). Forward-facing scenes are bounded by the box of the training frusta, or with `sampler.ndc`
marched in NeRF's NDC (the recentred forward-facing frame, `forward_facing_normalization`): the
cube [-1, 1]^3 of NDC, mapped onto the unit cube, holds everything from the near plane to
infinity, with steps linear in disparity (docs/design.md, "Scene kinds in Instant-NGP"). Each step marches a batch of rays through the cascaded occupancy grid
into packed samples, renders them with the packed renderer, and takes an L2 loss against the
pixels under the scene's background rule (a random colour per ray for RGBA data by default). The
ray count adapts each step toward a target number of samples.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch.profiler import record_function

from ngpkit.cameras import generate_rays, ndc_rays, ray_aabb
from ngpkit.cameras.rays import ndc_to_distance
from ngpkit.cameras.refinement import PoseRefinement
from ngpkit.data.background import render_color, training_colors, training_targets
from ngpkit.data.normalize import surround_extent
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.distributed import current as current_comm
from ngpkit.distributed import shard_dataclass
from ngpkit.errors import NgpError
from ngpkit.fields.appearance import HELD_OUT, AppearanceEmbedding, appearance_dim_for
from ngpkit.fields.ngp import NgpField, domain_resolution
from ngpkit.metrics import mse_to_psnr
from ngpkit.ops.mlp import resolve_precision
from ngpkit.ops.raymarch import PackedSamples
from ngpkit.render.dense import composite_intervals
from ngpkit.render.gradient_scaling import near_camera_scale, scale_gradient
from ngpkit.render.losses import distortion_loss, packed_weights
from ngpkit.render.packed import SplitField, render_packed, render_rounds, visible_samples_in_rounds
from ngpkit.samplers.occupancy import OccupancyGrid
from ngpkit.samplers.proposal import ProposalSampler, ProposalSamples, Spacing, anneal_factor, interlevel_loss
from ngpkit.tasks.config import budget_decay
from ngpkit.tasks.ngp_config import PRESETS, SAVED_RUN_DEFAULTS, NgpConfig, NgpModel, NgpOptim, NgpSampler
from ngpkit.tasks.protocol import RenderOutput, StepOutput
from ngpkit.tasks.radiance import RadianceTask

# the method's module (ngpkit.tasks.registry) offers its configuration beside the task
__all__ = ["PRESETS", "SAVED_RUN_DEFAULTS", "NgpConfig", "NgpModel", "NgpOptim", "NgpSampler", "NgpTask",
           "n_cascades_for", "uses_ndc"]


NEAR_GRADIENT_DISTANCE = 1.0  # unbounded scenes' default sampler.near_gradient_distance (the subject cube's side)


def uses_ndc(scene: Scene, ndc: bool = False) -> bool:
    """Whether Instant-NGP marches `scene` in NDC (`NgpSampler.ndc`, forward-facing scenes only)."""
    if ndc and not scene.forward_facing:
        raise NgpError(f"{scene.root}: sampler.ndc applies to forward-facing scenes only (this one is {scene.kind})")
    return bool(ndc)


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
    # Rays per rendering chunk: with render_rounds' 2^18 samples a round, each ray first marches
    # 4 samples (most rays of an object end within a few), not 32 of which most lie behind the
    # surface; memory stays bounded by the round.
    chunk = 1 << 16
    proposal_chunk = 1 << 12  # with proposal networks (a fixed 32 samples per ray): fern's fastest of 2^11..2^14

    def __init__(self, scene: Scene, config: NgpConfig, device: torch.device):
        super().__init__(scene, device, normalize_dirs=True)
        self.config = config
        self.comm = current_comm()  # data-parallel workers: each takes its share of the global batch
        model, sampler = config.model, config.sampler
        self.target_samples = sampler.target_samples or (2**18 if device.type == "cuda" else 2**16)
        # constant steps inside an object's box; steps growing with distance in real surroundings
        self.distortion = sampler.distortion if sampler.distortion is not None else (
            0.0 if scene.kind == "object" else 1e-3)
        # (NDC steps already grow with distance)
        self.ndc = uses_ndc(scene, sampler.ndc)
        self.near_gradient_distance = sampler.near_gradient_distance if sampler.near_gradient_distance is not None \
            else (NEAR_GRADIENT_DISTANCE if scene.kind == "unbounded" else 0.0)
        if self.near_gradient_distance < 0 or (self.ndc and sampler.near_gradient_distance):
            raise NgpError(f"{scene.root}: sampler.near_gradient_distance must be >= 0 and applies to rays "
                           "marched in the scene frame (not NDC)")
        if self.ndc:
            self.near_gradient_distance = 0.0  # NDC's t is not a distance from the camera
        self.compact = sampler.compact if sampler.compact is not None else scene.kind == "object"
        self.trained_alpha_threshold = 0.0  # what the last training step compacted with (see _march_visible)
        self.cone_angle = sampler.cone_angle if sampler.cone_angle is not None else (
            0.0 if scene.kind == "object" or self.ndc else 1 / 256)
        n_cascades = n_cascades_for(scene, sampler.ndc)
        self.grid = OccupancyGrid(torch.tensor([[0.0] * 3, [1.0] * 3]), n_cascades=n_cascades,
                                  resolution=sampler.grid_resolution, decay=sampler.grid_decay,
                                  threshold=sampler.grid_threshold, warmup_steps=sampler.grid_warmup,
                                  update_interval=sampler.grid_every)
        if model.contraction and scene.kind != "unbounded":
            raise NgpError(f"{scene.root}: model.contraction applies to unbounded scenes (this one is {scene.kind})")
        domain_scale, contracted = 2 ** (n_cascades - 1), model.contraction
        self.field = NgpField(encoding=model.encoding, n_levels=model.n_levels, n_features=model.n_features,
                              log2_T=model.log2_T, n_min=model.n_min,
                              n_max=domain_resolution(model.n_max, domain_scale, contracted),
                              hidden=model.hidden, density_layers=model.density_layers,
                              color_layers=model.color_layers, freq_bands=model.freq_bands,
                              appearance_dim=appearance_dim_for(scene.kind, model.appearance_dim),
                              domain_scale=domain_scale, contracted=contracted).to(device)
        self.appearance = AppearanceEmbedding(scene.train_indices(), self.field.appearance_dim).to(device) \
            if self.field.appearance_dim else None  # one vector per training image
        refine = model.pose_refine if model.pose_refine is not None else False
        if refine and self.ndc:
            raise NgpError(f"{scene.root}: model.pose_refine corrects rays in the scene frame, not in NDC "
                           "(set sampler.ndc=false)")
        self.pose_refinement = PoseRefinement(scene.train_indices()).to(device) if refine else None
        self.field.set_precision(resolve_precision(model.precision, device))
        use_proposal = sampler.proposal if sampler.proposal is not None else scene.kind != "object"
        self.proposal = ProposalSampler(sampler.proposal_samples, sampler.proposal_n_max,
                                        domain_scale=domain_scale, contracted=contracted).to(device) \
            if use_proposal else None  # with proposal networks the occupancy grid stays unused
        if self.proposal is not None:
            self.chunk = self.proposal_chunk
        ignored = [f"sampler.{name}" for name in ("render_alpha_threshold", "render_grid_threshold")
                   if getattr(sampler, name) is not None] + (["sampler.compact"] if sampler.compact else [])
        if self.proposal is not None and ignored:
            raise NgpError(f"{scene.root}: {', '.join(ignored)} apply to occupancy-grid marching, but this "
                           f"{scene.kind} scene is sampled by proposal networks (set sampler.proposal=false)")
        unused = [f"sampler.{name}" for name in ("render_proposal_samples", "render_samples_per_ray")
                  if getattr(sampler, name) is not None]
        if self.proposal is None and unused:
            raise NgpError(f"{scene.root}: {', '.join(unused)} apply to proposal sampling, but this {scene.kind} "
                           "scene marches the occupancy grid (set sampler.proposal=true)")
        # proposal partitions: linear in the marched t for NDC (already linear in disparity) and
        # objects; in disparity from the near bound in the box of forward-facing frusta; for unbounded
        # scenes (cameras inside the grid, near bounds of almost 0) linear over the first unit and in
        # disparity beyond
        self.spacing = "linear" if self.ndc or scene.kind == "object" else \
            "disparity" if scene.kind == "forward-facing" else "piecewise"
        self.occupied = [1.0] * n_cascades  # occupied fraction per cascade, as of the last grid update
        self.sampler = PixelSampler(scene, "train", device="cpu") if scene.images else None
        self.n_rays = sampler.initial_rays or max(self.target_samples // 512, sampler.min_rays)
        center, half = torch.tensor(self.grid.meta.center), torch.tensor(self.grid.meta.half) * 2 ** (n_cascades - 1)
        self.box = ((center - half).float(), (center + half).float())
        if self.ndc:  # NeRF's NDC of the first training camera (a forward-facing capture has one focal)
            first = int(scene.train_indices()[0])
            self.ndc_camera = (int(scene.cameras.height[first]), int(scene.cameras.width[first]),
                               float(scene.cameras.fx[first]))
            self.ndc_extent = self._ndc_extent(scene)

    # --- protocol -------------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        mlp = list(self.field.density_mlp.parameters()) + list(self.field.color_mlp.parameters())
        tables = list(self.field.encoding.parameters())
        if self.proposal is not None:
            tables += [network.encoding.table for network in self.proposal.networks]
            mlp += [weight for network in self.proposal.networks for weight in network.mlp.parameters()]
        optim = self.config.optim
        return [{"params": tables, "weight_decay": 0.0},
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
        if step % self.grid.update_interval or self.proposal is not None:
            return
        with torch.no_grad():  # computed on rank 0, marched by every worker (ngpkit.distributed)
            self.comm.on_main_then_broadcast(
                lambda: self.grid.update(step, lambda x: self.field.density(x.to(self.device)).float().cpu()),
                self.grid, "occupancy-grid broadcast")
            self.occupied = self.grid.cascade_occupancy()  # logged: how much of each cascade the march visits

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "domain_scale": self.field.domain_scale,
                "grid": self.grid.state_dict(), "n_rays": self.n_rays,
                "alpha_threshold": self.trained_alpha_threshold,
                **({"appearance": self.appearance.state_dict()} if self.appearance is not None else {}),
                **({"pose_refinement": self.pose_refinement.state_dict()} if self.pose_refinement is not None else {}),
                **({"proposal": self.proposal.state_dict()} if self.proposal is not None else {})}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        # runs from before the field encoded the whole cascaded box read the unit cube's features (clamped)
        self.field.domain_scale = float(state.get("domain_scale", 1.0))
        if self.appearance is not None:
            self.appearance.load_state_dict(state["appearance"])
        if self.proposal is not None:
            self.proposal.load_state_dict(state["proposal"])
        if self.pose_refinement is not None:
            self.pose_refinement.load_state_dict(state["pose_refinement"])
        self.grid.load_state_dict(state["grid"])
        self.n_rays = int(state["n_rays"])
        # checkpoints from before the mean clamp compacted with the fixed threshold
        self.trained_alpha_threshold = float(state.get("alpha_threshold", self.config.sampler.alpha_threshold))

    # --- rendering ------------------------------------------------------------------------
    @property
    def render_alpha_threshold(self) -> float:
        """The alpha below which inference drops samples (see NgpSampler.render_alpha_threshold)."""
        chosen = self.config.sampler.render_alpha_threshold
        if chosen is not None:
            return chosen
        return self.trained_alpha_threshold if self.compact else 0.0

    @property
    def appearance_protocol(self) -> str | None:
        """What held-out views are rendered with (reported in the eval JSON)."""
        return HELD_OUT if self.appearance is not None else None

    def _field_fn(self, points: torch.Tensor, dirs: torch.Tensor, appearance: torch.Tensor | None = None):
        """The field at points; with embeddings, `appearance` per point (default: the held-out one)."""
        if self.appearance is not None and appearance is None:
            appearance = self.appearance.held_out(points.shape[0])
        return self.field(points.to(self.device), dirs.to(self.device), appearance)

    def _training_field_fn(self, views: torch.Tensor, samples):
        """The field for a training batch: each sample sees its ray's image's embedding, and with
        `near_gradient_distance` its outputs' gradients are scaled by min(1, (t / d)^2)
        (`ngpkit.render.gradient_scaling`: fewer floaters in front of the training cameras)."""
        codes = self.appearance.for_samples(views, samples.ray_indices) if self.appearance is not None else None
        if not self.near_gradient_distance:
            return self._field_fn if codes is None else (lambda points, dirs: self._field_fn(points, dirs, codes))
        scale = near_camera_scale(samples.t_mids.to(self.device), self.near_gradient_distance)

        def field_fn(points, dirs):
            sigma, rgb = self._field_fn(points, dirs, codes)
            return scale_gradient(sigma.reshape(-1), scale), scale_gradient(rgb, scale)

        return field_fn

    def _density_fn(self, points: torch.Tensor) -> torch.Tensor:
        return self.field.density(points.to(self.device)).float().cpu()

    @torch.no_grad()
    def query(self, points: torch.Tensor, dirs: torch.Tensor):
        """Density and colour at method-frame points (for NDC, density per unit of the NDC cube,
        zero before the near plane)."""
        grid_points, seen = self._grid_points(points.cpu())
        sigma, rgb = self._field_fn(grid_points, dirs)
        return sigma.float().cpu() * seen, rgb.float().cpu()

    def _marched_rays(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor | None = None):
        """(origins, unit dirs, t_near, t_far, view dirs or None) of the rays the grid marches: the
        method-frame rays clipped to the box and starting no closer than the view's `near` bound
        [R] (cameras inside the grid, in real captures, would otherwise grow floaters right in
        front of themselves: a 360 capture's sky rendered at a tenth of its near bound), or for
        NDC their NDC rays mapped onto the unit cube (t from 0 at the near plane to the far face at
        infinity) with the world directions kept for the colour."""
        if not self.ndc:
            t_near, t_far, _ = ray_aabb(origins, dirs, self.box[0], self.box[1])
            if near is not None:
                t_near = torch.maximum(t_near, near.to(t_near))
            return origins, dirs, t_near, t_far, None
        o, d = self._ndc_cube_rays(origins, dirs)
        d = d / d.norm(dim=-1, keepdim=True)
        t_near, t_far, _ = ray_aabb(o, d, self.box[0], self.box[1])
        return o, d, t_near, t_far, dirs

    def _ndc_cube_rays(self, origins: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """NDC rays (`ndc_rays`) in the unit cube: z' in [-1, 1] onto [0, 1], and x', y' in
        [-e, e] (`ndc_extent`) onto [0, 1]; the directions keep their NDC length."""
        height, width, focal = self.ndc_camera
        o, d = ndc_rays(origins, dirs, height, width, focal, near=1.0)
        scale = self._ndc_scale(o.dtype)
        return (o / scale + 1.0) / 2.0, d / scale / 2.0

    def _ndc_scale(self, dtype: torch.dtype) -> torch.Tensor:
        """(e_x, e_y, 1): NDC divided by this spans [-1, 1]^3 (see `_ndc_extent`)."""
        return torch.tensor([*self.ndc_extent, 1.0], dtype=dtype)

    def _ndc_extent(self, scene: Scene) -> tuple[float, float]:
        """The NDC half-widths (x', y') that hold every training view's frustum: the NDC of the
        first camera is [-1, 1] across its own image, but cameras beside it see past its edges,
        which a cube of [-1, 1] would cut off (black corners in held-out views)."""
        idx = torch.as_tensor(scene.train_indices()).long()
        cams = scene.cameras
        height, width, focal = self.ndc_camera
        extent = [1.0, 1.0]
        for u, v in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)):  # the image corners
            origins, dirs = generate_rays(cams, idx, cams.width[idx].float() * u, cams.height[idx].float() * v)
            o, d = ndc_rays(origins.double(), dirs.double(), height, width, focal, near=1.0)
            for end in (o, o + d):  # the near plane and infinity
                extent = [max(extent[k], float(end[:, k].abs().max())) for k in range(2)]
        return (extent[0] * 1.02, extent[1] * 1.02)  # a margin of 2 %

    def _grid_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(points in the grid's unit cube, in front of the near plane) of method-frame points: the
        identity, or the NDC map (x, y, z) -> (a_x x / z, a_y y / z, 1 + 2 / z) over `_ndc_scale` onto the cube."""
        if not self.ndc:
            return points, torch.ones(points.shape[0], dtype=torch.bool)
        height, width, focal = self.ndc_camera
        z = points[:, 2].clamp(max=-1e-6)
        ndc = torch.stack([-focal / (0.5 * width) * points[:, 0] / z, -focal / (0.5 * height) * points[:, 1] / z,
                           1.0 + 2.0 / z], dim=-1)
        return (ndc / self._ndc_scale(ndc.dtype) + 1.0) / 2.0, points[:, 2] <= -1.0

    def _march(self, origins, dirs, jitter=None, max_samples_per_ray=None, t_near=None, t_far=None,
               threshold=None):
        if t_near is None:
            t_near, t_far, _ = ray_aabb(origins, dirs, self.box[0], self.box[1])
        return self.grid.march(origins, dirs, t_near, t_far, cone_angle=self.cone_angle, jitter=jitter,
                               max_samples_per_ray=max_samples_per_ray or self.config.sampler.max_samples_per_ray,
                               threshold=threshold)

    @property
    def render_grid_threshold(self) -> float:
        """The occupancy threshold inference marches with (see NgpSampler.render_grid_threshold)."""
        sampler = self.config.sampler
        if sampler.render_grid_threshold is not None:
            return sampler.render_grid_threshold
        return 0.05 if self.compact else sampler.grid_threshold

    @property
    def cut_options(self) -> dict | None:
        return None if self.ndc else {"cut_at_far": True}  # NDC's t is no distance

    @torch.no_grad()
    def render_rays(self, origins, dirs, near, far, first_weights: torch.Tensor | None = None,
                    cut_at_far: bool = False) -> RenderOutput:
        """Inference: march in rounds and retire rays whose transmittance fell below 1e-4; with
        proposal networks, `first_weights` gives the first network's histograms (`render_camera`).
        Rays end where they leave the grid's box, or with `cut_at_far` at `far` if that is sooner
        (in the scene frame; the floater report, `near_weight_share`)."""
        world_o, world_d = origins.cpu(), dirs.cpu()
        origins, dirs, t_near, t_far, view_dirs = self._marched_rays(world_o, world_d, torch.as_tensor(near).cpu())
        if cut_at_far:
            if self.ndc:
                raise NgpError("render_rays: cut_at_far is for rays marched in the scene frame, not NDC")
            t_far = torch.maximum(torch.minimum(t_far, torch.as_tensor(far).cpu().to(t_far)), t_near)
        background = torch.tensor(render_color(self.scene.background))
        if self.proposal is not None:
            out = self._render_proposed(origins, dirs, t_near, t_far, view_dirs, background, first_weights)
        else:
            out = self._render_marched(origins, dirs, t_near, t_far, view_dirs, background)
        depth = out.depth
        if self.ndc:  # expected NDC parameter -> distance along the world ray
            opacity = out.opacity.clamp_min(1e-10)
            t_ndc = depth / opacity / self._ndc_length(world_o, world_d)
            depth = ndc_to_distance(t_ndc, world_o, world_d, near=1.0) * out.opacity
        return RenderOutput(rgb=out.rgb, depth=depth, opacity=out.opacity)

    def _render_marched(self, origins, dirs, t_near, t_far, view_dirs, background):
        """Inference through the occupancy grid, in rounds (`render_rounds`)."""
        t_near, t_far = self._clip_to_occupied(origins, dirs, t_near, t_far)
        grid_threshold = self.render_grid_threshold

        def march_fn(o, d, tn, tf, k):
            return self._march(o, d, max_samples_per_ray=k, t_near=tn, t_far=tf, threshold=grid_threshold)

        return render_rounds(self._field_fn, march_fn, origins, dirs, t_near, t_far, background=background,
                             max_samples_per_ray=self.config.sampler.max_samples_per_ray,
                             alpha_threshold=self.render_alpha_threshold, view_dirs=view_dirs,
                             split_field=SplitField(self._geometry_fn, self._color_fn))

    def _render_proposed(self, origins, dirs, t_near, t_far, view_dirs, background,
                         first_weights: torch.Tensor | None = None) -> RenderOutput:
        """Inference with proposal networks: every ray has the same K samples, so the field and
        compositing work on dense (R, K) tensors (no packing), and the view direction's encoding
        is computed once per ray."""
        device, k = self.device, self.render_samples[1]
        proposed = self._proposed(origins, dirs, t_near, t_far, first_weights=first_weights)
        origins, dirs = origins.to(device), dirs.to(device)
        n_rays = origins.shape[0]
        t_mids, deltas = proposed.t_mids, proposed.t_deltas
        points = origins[:, None, :] + dirs[:, None, :] * t_mids[..., None]  # sample_points' rounding
        sigma, features = self.field.geometry(points.view(-1, 3))
        appearance = self.appearance.held_out(1)[0] if self.appearance is not None else None
        rgb = self.field.color_per_ray(features, (dirs if view_dirs is None else view_dirs).to(device), k, appearance)
        out = composite_intervals(sigma.view(n_rays, k).to(t_mids), rgb.view(n_rays, k, 3).to(t_mids), t_mids, deltas,
                                  background=background.to(device))
        return RenderOutput(rgb=out["rgb"].cpu(), depth=out["depth"].cpu(), opacity=out["opacity"].cpu())

    def _proposed(self, origins, dirs, t_near, t_far, generator: torch.Generator | None = None,
                  first_weights: torch.Tensor | None = None, step: int | None = None) -> ProposalSamples:
        """The proposal networks' samples of marched rays: given a generator (training) jittered,
        with gradients, at the trained counts; else at `render_samples`. `first_weights`: the first
        network's histograms, given; `step` (training): the step, for the proposals' annealing
        (`sampler.proposal_anneal_steps`)."""
        device, sampler = self.device, self.config.sampler
        anneal = anneal_factor(step, sampler.proposal_anneal_steps) if step is not None else 1.0
        proposal_samples, samples_per_ray = (sampler.proposal_samples, sampler.samples_per_ray) \
            if generator is not None else self.render_samples
        return self.proposal(origins.to(device), dirs.to(device), self._spacing(t_near, t_far, origins), samples_per_ray,
                             generator, first_weights, proposal_samples, anneal)

    @property
    def render_samples(self) -> tuple[tuple[int, ...], int]:
        """(each proposal network's, the field's) samples per ray at inference: the trained counts
        unless `sampler.render_proposal_samples` / `render_samples_per_ray` say otherwise."""
        sampler = self.config.sampler
        return (tuple(sampler.render_proposal_samples or sampler.proposal_samples),
                sampler.render_samples_per_ray or sampler.samples_per_ray)

    def _spacing(self, t_near: torch.Tensor, t_far: torch.Tensor, origins: torch.Tensor) -> Spacing:
        """The proposal partition of marched rays; for unbounded scenes from at least
        `proposal_min_near`, and `proposal_near_fraction` of the way from each ray's origin to the
        subject's cube (the unit cube)."""
        if self.scene.kind == "unbounded":
            sampler = self.config.sampler
            near = torch.full_like(t_near, sampler.proposal_min_near)
            if sampler.proposal_near_fraction:
                outside = ((origins.to(t_near) - 0.5).abs() - 0.5).clamp_min(0.0)  # per axis, beyond the cube
                near = torch.maximum(near, sampler.proposal_near_fraction * outside.norm(dim=-1))
            t_near = torch.minimum(torch.maximum(t_near, near), t_far)
        return Spacing(self.spacing, t_near.to(self.device), torch.maximum(t_far, t_near).to(self.device))

    @torch.no_grad()
    def render_camera(self, cameras, index: int, near: float, far: float) -> dict[str, np.ndarray]:
        """A whole image; with proposal networks and `sampler.render_proposal_stride` s > 1, the
        first network is evaluated on every s-th pixel of each row and column only, and each
        pixel takes the maximum of the histograms at the corners of its s x s cell
        (`_render_shared_pixels`): an upper bound of what lies along any of those rays, which the
        later networks refine per pixel."""
        stride = self.config.sampler.render_proposal_stride
        if self.proposal is None or stride == 1:
            return super().render_camera(cameras, index, near, far)
        shared = self._coarse_first_histograms(cameras, index, near, stride)
        return self.render_camera_with(functools.partial(self._render_shared_pixels, shared), cameras, index, near, far)

    def _coarse_first_histograms(self, cameras, index: int, near: float,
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
        weights = []
        for start in range(0, px.numel(), self.chunk):
            sl = slice(start, start + self.chunk)
            o, d = generate_rays(cameras, index, px[sl], py[sl], normalize=self.normalize_dirs)
            o, d, t_near, t_far, _ = self._marched_rays(o, d, torch.full((o.shape[0],), float(near)))
            weights.append(self.proposal.first_histogram(o.to(self.device), d.to(self.device),
                                                         self._spacing(t_near, t_far, o), self.render_samples[0]))
        return torch.cat(weights).view(len(ys), len(xs), -1), ys, xs

    def _render_shared_pixels(self, shared: tuple[torch.Tensor, torch.Tensor, torch.Tensor], cameras, index: int,
                              px: torch.Tensor, py: torch.Tensor, near: float, far: float) -> RenderOutput:
        """A chunk of pixels whose first proposal histograms are the maxima over their cells' corners
        in `shared` (`_coarse_first_histograms`)."""
        coarse, ys, xs = shared
        # the lattice rows and columns at or before, and at or after, each pixel: its cell's corners
        r0, r1 = torch.searchsorted(ys, py, right=True) - 1, torch.searchsorted(ys, py)
        c0, c1 = torch.searchsorted(xs, px, right=True) - 1, torch.searchsorted(xs, px)
        first = torch.maximum(torch.maximum(coarse[r0, c0], coarse[r0, c1]), torch.maximum(coarse[r1, c0], coarse[r1, c1]))
        return self.render_pixels(cameras, index, px, py, near, far, first_weights=first)

    def _clip_to_occupied(self, origins, dirs, t_near, t_far):
        """The marching intervals cut to the box of the occupied cells: the same samples (up to the
        lattice's start); rays that miss that box cost nothing (on a trained lego grid, whose stray
        occupied cells reach the box's faces, it is the whole box)."""
        box = self.grid.occupied_box()
        if box is None:
            return t_near, t_near
        b_near, b_far, hit = ray_aabb(origins, dirs, box[0], box[1])
        t_near = torch.maximum(t_near, b_near)
        t_far = torch.where(hit, torch.minimum(t_far, b_far), t_near)
        return t_near, torch.maximum(t_far, t_near)

    def _geometry_fn(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sigma, features = self.field.geometry(points.to(self.device))
        return sigma.float().cpu(), features

    def _color_fn(self, features: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        appearance = self.appearance.held_out(features.shape[0]) if self.appearance is not None else None
        return self.field.color(features, dirs.to(self.device), appearance).cpu()

    def _ndc_length(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """|d| of the unit-cube NDC rays: the marched t at NDC parameter 1."""
        return self._ndc_cube_rays(origins, dirs)[1].norm(dim=-1)

    @torch.no_grad()
    def _march_visible(self, step: int, origins, dirs, jitter, t_near, t_far) -> tuple[PackedSamples, int]:
        """(the samples the differentiable pass sees, the marched count) of a training batch:
        marched in rounds that stop at opaque points (`visible_samples_in_rounds`), then all of
        them during the grid's warm-up, else those visible at alpha >= min(alpha_threshold, the
        mean alpha of the marched samples over all workers). The clamp, like the occupancy grid's,
        keeps the denser samples while every density is still small, where a fixed threshold could
        drop them all and stop training; on lego the mean is far above 1e-2 after the warm-up."""
        sampler = self.config.sampler

        def march_fn(o, d, tn, tf, k, j):
            with record_function("march"):
                return self._march(o, d, j, max_samples_per_ray=k, t_near=tn, t_far=tf)

        def density_fn(points):
            with record_function("density pass"):
                return self._density_fn(points)

        def threshold(alpha: torch.Tensor) -> float:
            if step < sampler.grid_warmup:
                value = 0.0
            else:  # every worker gets here once per step (with no samples too): the sum is collective
                total, count = float(alpha.double().sum()), float(alpha.numel())
                if self.comm.distributed:
                    total, count = self.comm.sum([total, count], "summing alphas")
                value = min(sampler.alpha_threshold, total / count) if count else sampler.alpha_threshold
            self.trained_alpha_threshold = value
            return value

        return visible_samples_in_rounds(march_fn, density_fn, origins, dirs, t_near, t_far, jitter=jitter,
                                         round_samples=sampler.compact_round,
                                         max_samples_per_ray=sampler.max_samples_per_ray, alpha_threshold=threshold)

    def targets(self, batch, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(target colours, background colour per ray) of a training batch: RGBA pixels over a
        random colour per ray when `random_background` (so the model learns alpha), else by the
        scene's background rule (ngpkit.data.background)."""
        bg = training_colors(self.scene.background, len(batch), generator, self.config.sampler.random_background,
                             self.device)
        return training_targets(batch.rgba.to(self.device), self.scene.background, bg), bg

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        # The named ranges mark the stages for `ngp bench ngp DATA --profile` (free without a profiler).
        sampler = self.config.sampler
        with record_function("sample rays"):
            batch = self.require_sampler().sample(self.n_rays, generator, jitter=self.config.sampler.pixel_jitter)
            jitter = torch.rand(len(batch), generator=generator)
            target, bg = self.targets(batch, generator)  # the same draws, in the same order, as at their use
        n_global = len(batch)
        if self.comm.distributed:  # every worker draws the global batch (one random stream) and keeps its share
            part = self.comm.shard(n_global)
            batch, jitter, target, bg = shard_dataclass(batch, part), jitter[part], target[part], bg[part]
        origins, dirs, t_near, t_far, view_dirs = self._marched_rays(batch.origins, batch.directions, batch.near)
        render_o, render_d = origins, dirs  # what the differentiable pass renders from
        if self.pose_refinement is not None:  # corrected rays; the samplers see them without gradients
            render_o, render_d = self.pose_refinement(batch.view, origins.to(self.device), dirs.to(self.device))
            origins, dirs = render_o.detach().cpu(), render_d.detach().cpu()
            _, _, t_near, t_far, _ = self._marched_rays(origins, dirs, batch.near)
        proposed = None
        if self.proposal is not None:
            with record_function("proposal"):
                proposed = self._proposed(origins, dirs, t_near, t_far, generator, step=step)
            samples, marched = proposed.samples, sum(sampler.proposal_samples) * origins.shape[0]
        elif self.compact:
            samples, marched = self._march_visible(step, origins, dirs, jitter, t_near, t_far)
        else:
            with record_function("march"):
                samples = self._march(origins, dirs, jitter, t_near=t_near, t_far=t_far)
            marched = samples.n_samples
        with record_function("render"):
            packed = samples.to(self.device)
            out = render_packed(self._training_field_fn(batch.view, samples), render_o.to(self.device),
                                render_d.to(self.device), packed, background=bg,
                                view_dirs=None if view_dirs is None else view_dirs.to(self.device))
        with record_function("loss"):
            mse_loss = torch.mean((out.rgb - target) ** 2)
            loss = mse_loss
            if self.distortion > 0 and packed.n_samples:
                weights = packed_weights(out.sigmas, packed.deltas, packed.ray_indices, packed.packed_info)
                # with proposals over the normalised ray coordinate s, as mip-NeRF 360 (in t, far
                # intervals of an unbounded scene's background pay for their length)
                mids, deltas = (packed.t_mids, packed.deltas) if proposed is None else (
                    proposed.s_mids, proposed.s_deltas)
                loss = loss + self.distortion * distortion_loss(weights, mids, deltas,
                                                                packed.ray_indices, packed.packed_info).mean()
            if proposed is not None:
                weights = out.weights.reshape(origins.shape[0], sampler.samples_per_ray)
                loss = loss + sampler.proposal_loss * interlevel_loss(proposed.s_edges, weights, proposed.histograms)
            if self.pose_refinement is not None:
                loss = loss + self.pose_refinement.penalty(self.config.optim.pose_rotation_l2,
                                                           self.config.optim.pose_translation_l2)
        n_samples = samples.n_samples
        # Adapt the ray count toward the target sample count (the paper's batch-size rule), over all workers.
        total = self.comm.sum([n_samples], "summing sample counts")[0] if self.comm.distributed else n_samples
        per_ray = max(total / max(n_global, 1), 1.0)
        self.n_rays = int(min(max(self.target_samples / per_ray, sampler.min_rays), sampler.max_rays))
        mse = float(mse_loss.detach())
        return StepOutput(loss=loss, log={"psnr": mse_to_psnr(max(mse, 1e-10)), "rays": n_global,
                                          "samples_per_ray": per_ray,
                                          "marched_per_ray": marched / max(origins.shape[0], 1),
                                          **({"occupied": self.occupied} if proposed is None else {}),
                                          **({"alpha_threshold": self.trained_alpha_threshold} if self.compact else {})},
                          rays=origins.shape[0], samples=n_samples)
