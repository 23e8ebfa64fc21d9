"""Instant-NGP for radiance fields (Müller et al. 2022; DESIGN.md §2).

The scene is normalised into the unit cube (Blender: x / 3 + 0.5 as instant-ngp; real captures:
the cameras' frustum box, with cascades for what lies outside). Each step marches a batch of rays
through the cascaded occupancy grid into packed samples, evaluates the field on them, composites,
and takes an L2 loss against the pixels composited on a random background colour per ray (RGBA
data). The ray count adapts each step toward a target number of samples (2^18 by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ngpkit.cameras import ray_aabb
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.fields.ngp import NgpField
from ngpkit.data.background import render_color, training_colors, training_targets
from ngpkit.ops.mlp import resolve_precision
from ngpkit.render.packed import render_packed, render_rounds
from ngpkit.samplers.occupancy import OccupancyGrid
from ngpkit.tasks.radiance import RadianceTask, RenderOutput
from ngpkit.train import StepOutput


@dataclass
class NgpConfig:
    """Instant-NGP's NeRF configuration (defaults as the paper)."""

    encoding: str = "hash"  # hash | dense | frequency (the paper's encoding comparison)
    n_levels: int = 16
    n_features: int = 2
    log2_T: int = 19
    n_min: int = 16
    n_max: int = 2048  # x the scene scale (aabb_scale) for real captures
    hidden: int = 64
    density_layers: int = 1
    color_layers: int = 2
    freq_bands: int = 12  # frequency encoding only
    lr: float = 1e-2
    weight_decay: float = 1e-6  # L2 on MLP weights only
    decay_start: int = 20000
    decay_every: int = 10000
    decay_factor: float = 0.33
    # Samples per step; the ray count adapts toward it. None: the paper's 2^18 on a GPU, 2^16 on a
    # CPU, where four times as many optimizer steps per minute train faster.
    target_samples: int | None = None
    initial_rays: int | None = None  # None: target_samples / 512 (the grid starts fully occupied)
    min_rays: int = 64
    max_rays: int = 2**16
    grid_resolution: int = 128
    grid_every: int = 16
    grid_warmup: int = 256
    grid_decay: float = 0.95
    grid_threshold: float = 0.01
    cone_angle: float | None = None  # None: 0 for synthetic scenes, 1/256 for real captures
    max_samples_per_ray: int = 1024
    # MLP matrix products: fp32, bf16 (fp32 weights and accumulation), or auto: bf16 where the CPU
    # has AMX, else fp32 (on lego, 10 min: bf16 5,389 steps and 30.08 dB against fp32's 4,099 and 29.66)
    precision: str = "auto"
    random_background: bool = True
    val_views: int = 3


PRESETS: dict[str, dict] = {
    "paper": {},
    # Fewer samples per step so that a 2-core CPU takes many more optimizer steps per minute.
    "cpu": {"target_samples": 2**16},
    "gpu": {"target_samples": 2**18},
    # The encoding comparison of the paper (Fig. 8 / §5.4): frequency encoding with a larger MLP.
    "frequency": {"encoding": "frequency", "hidden": 128, "density_layers": 3, "color_layers": 2},
    "dense": {"encoding": "dense"},
}


def n_cascades_for(scene: Scene) -> int:
    """One cascade per power of two of the scene's stated extent (instant-ngp's aabb_scale;
    cascade 0 is the unit cube), else 1."""
    return max(1, int(math.ceil(math.log2(max(scene.extent_scale or 1.0, 1.0)))) + 1)


class NgpTask(RadianceTask):
    def __init__(self, scene: Scene, config: NgpConfig, device: torch.device):
        super().__init__(scene, device, val_views=config.val_views, normalize_dirs=True)
        if config.target_samples is None:
            config.target_samples = 2**18 if device.type == "cuda" else 2**16
        self.config = config
        # constant steps inside an object's box; steps growing with distance in real surroundings
        self.cone_angle = config.cone_angle if config.cone_angle is not None else (0.0 if scene.kind == "object" else 1 / 256)
        # Cascades: the unit cube, and one more per power of two needed to hold the cameras' far points.
        n_cascades = n_cascades_for(scene)
        self.grid = OccupancyGrid(torch.tensor([[0.0] * 3, [1.0] * 3]), n_cascades=n_cascades,
                                  resolution=config.grid_resolution, decay=config.grid_decay,
                                  threshold=config.grid_threshold, warmup_steps=config.grid_warmup,
                                  update_interval=config.grid_every)
        n_max = config.n_max * 2 ** (n_cascades - 1)
        self.field = NgpField(encoding=config.encoding, n_levels=config.n_levels, n_features=config.n_features,
                              log2_T=config.log2_T, n_min=config.n_min, n_max=n_max, hidden=config.hidden,
                              density_layers=config.density_layers, color_layers=config.color_layers,
                              freq_bands=config.freq_bands).to(device)
        self.field.set_precision(resolve_precision(config.precision, device))
        self.sampler = PixelSampler(scene, "train", device="cpu")
        self.n_rays = config.initial_rays or max(config.target_samples // 512, config.min_rays)
        lo = torch.tensor(self.grid.meta.center) - torch.tensor(self.grid.meta.half) * 2 ** (n_cascades - 1)
        hi = torch.tensor(self.grid.meta.center) + torch.tensor(self.grid.meta.half) * 2 ** (n_cascades - 1)
        self.box = (lo.float(), hi.float())

    # --- protocol -------------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        mlp = list(self.field.density_mlp.parameters()) + list(self.field.color_mlp.parameters())
        return [{"params": list(self.field.encoding.parameters()), "weight_decay": 0.0},
                {"params": mlp, "weight_decay": self.config.weight_decay}]

    def lr_factor(self, step: int, progress: float) -> float:
        cfg = self.config
        if step < cfg.decay_start:
            return 1.0
        return cfg.decay_factor ** ((step - cfg.decay_start) // cfg.decay_every + 1)

    def after_step(self, step: int, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.grid.update(step, lambda x: self.field.density(x.to(self.device)).float().cpu())

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "grid": self.grid.state_dict(), "n_rays": self.n_rays}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        self.grid.load_state_dict(state["grid"])
        self.n_rays = int(state["n_rays"])

    # --- rendering ------------------------------------------------------------------------
    def _march(self, origins, dirs, jitter):
        t_near, t_far, _ = ray_aabb(origins, dirs, self.box[0], self.box[1])
        return self.grid.march(origins, dirs, t_near, t_far, cone_angle=self.cone_angle,
                               max_samples_per_ray=self.config.max_samples_per_ray, jitter=jitter)

    @torch.no_grad()
    def query(self, points: torch.Tensor, dirs: torch.Tensor):
        sigma, rgb = self._field_fn(points, dirs)
        return sigma.float().cpu(), rgb.float().cpu()

    def _field_fn(self, points: torch.Tensor, dirs: torch.Tensor):
        return self.field(points.to(self.device), dirs.to(self.device))

    @torch.no_grad()
    def render_rays(self, origins, dirs, near, far, view: int) -> RenderOutput:
        """Inference: march in rounds and retire rays whose transmittance fell below 1e-4."""
        origins, dirs = origins.cpu(), dirs.cpu()
        t_near, t_far, _ = ray_aabb(origins, dirs, self.box[0], self.box[1])

        def march_fn(o, d, tn, tf, k):
            return self.grid.march(o, d, tn, tf, cone_angle=self.cone_angle, max_samples_per_ray=k)

        bg = torch.tensor(render_color(self.scene.background))
        out = render_rounds(self._field_fn, march_fn, origins, dirs, t_near, t_far, background=bg,
                            max_samples_per_ray=self.config.max_samples_per_ray)
        return RenderOutput(rgb=out.rgb, depth=out.depth, opacity=out.opacity)

    def targets(self, batch, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(target colours, background colour per ray) of a training batch: RGBA pixels over a
        random colour per ray when `random_background` (so the model learns alpha), else by the
        scene's background rule (ngpkit.data.background)."""
        bg = training_colors(self.scene.background, len(batch), generator, self.config.random_background, self.device)
        return training_targets(batch.rgba.to(self.device), self.scene.background, bg), bg

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        cfg = self.config
        batch = self.sampler.sample(self.n_rays, generator)
        origins, dirs = batch.origins, batch.directions
        jitter = torch.rand(origins.shape[0], generator=generator)
        samples = self._march(origins, dirs, jitter)
        target, bg = self.targets(batch, generator)
        out = render_packed(self._field_fn, origins.to(self.device), dirs.to(self.device), samples.to(self.device),
                            background=bg)
        loss = torch.mean((out.rgb - target) ** 2)
        n_samples = samples.n_samples
        # Adapt the ray count toward the target sample count (instant-ngp's batch-size rule).
        per_ray = max(n_samples / max(origins.shape[0], 1), 1.0)
        self.n_rays = int(min(max(cfg.target_samples / per_ray, cfg.min_rays), cfg.max_rays))
        mse = float(loss.detach())
        return StepOutput(loss=loss, log={"psnr": -10.0 * math.log10(max(mse, 1e-10)), "rays": origins.shape[0],
                                          "samples_per_ray": per_ray},
                          rays=origins.shape[0], samples=n_samples)
