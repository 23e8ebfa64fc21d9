"""NeRF as in Mildenhall et al. (2020): frequency encoding, 8x256 MLP, coarse + fine
hierarchical sampling, coarse + fine MSE, Adam with exponential decay 5e-4 -> 5e-5
(docs/design.md, "NeRF").

Points are fed to the encoding in the scene's normalised frame: object and unbounded scenes are
divided by the aabb's half-extent (so the region of interest lies in [-1, 1]^3, as the paper's
γ assumes), forward-facing scenes are rendered in NDC (already in [-1, 1]).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, ClassVar, Literal

import numpy as np
import torch

from ngpkit.cameras import ndc_rays
from ngpkit.cameras.rays import ndc_to_distance
from ngpkit.data.background import render_color, training_colors, training_targets
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.distributed import Comm, shard_dataclass
from ngpkit.errors import NgpError
from ngpkit.fields.nerf import NeRFField
from ngpkit.metrics import mse_to_psnr
from ngpkit.samplers.pdf import hierarchical_samples
from ngpkit.samplers.stratified import stratified_samples
from ngpkit.tasks.config import Loop, Optim, SceneData
from ngpkit.tasks.protocol import StepOutput
from ngpkit.tasks.radiance import RadianceTask
from ngpkit.tasks.validation import Relation, at_least, between, positive
from ngpkit.volume import RenderOutput, composite_dense


@dataclass
class NerfModel:
    """The MLP and its encodings (the paper's Fig. 7)."""

    pos_freqs: Annotated[int, between(0, 32)] = 10
    """Frequency bands L for positions (0: no positional encoding)."""
    dir_freqs: Annotated[int, between(0, 32)] = 4
    """Frequency bands L for view directions."""
    layers: Annotated[int, at_least(1)] = 8
    """Layers of the trunk (saved runs' `model.depth`)."""
    width: Annotated[int, at_least(1)] = 256
    """Width of the trunk."""
    skip_layer: Annotated[int, at_least(-1)] = 4
    """The encoded input joins the activation after this layer (0-based; the paper's 5th); -1: none."""
    use_viewdirs: bool = True
    """Colour depends on the view direction."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Matrix products in bfloat16 (fp32 master weights; fast on CPUs with AMX) or fp32."""
    relations: ClassVar[tuple[Relation, ...]] = (
        (("skip_layer", "layers"), lambda s: s.skip_layer < s.layers,
         "skip_layer ({skip_layer}) must be below layers ({layers}), or -1 for none"),
    )


@dataclass
class NerfSamplerConfig:
    """Rays per step and samples per ray."""

    rays: Annotated[int, at_least(1)] = 4096
    """Rays per step."""
    n_coarse: Annotated[int, at_least(1)] = 64
    """Stratified samples per ray (the coarse network)."""
    n_fine: Annotated[int, at_least(0)] = 128
    """Extra samples from the coarse weights (0: no hierarchical sampling)."""
    perturb: bool = True
    """Jitter the stratified samples in training."""
    raw_noise_std: Annotated[float | None, at_least(0)] = None
    """N(0, std^2) on raw density in training; None: 1 in NDC (the original code's forward-facing setting), else 0."""
    pass_samples: Annotated[int | None, at_least(1)] = None
    """Samples per forward/backward pass (a larger batch is split, gradients summed); None: 2^18 CPU, 2^21 CUDA."""


@dataclass
class NerfOptim(Optim):
    """Adam with an exponential learning-rate decay over the run."""

    lr_final: Annotated[float, positive()] = 5e-5
    """Learning rate at the end of the run."""
    decay_steps: Annotated[int | None, at_least(1)] = None
    """Steps of the decay; None: over the run's budget (steps or minutes)."""


@dataclass
class NerfConfig:
    """NeRF as Mildenhall et al. (2020) describe it."""

    data: SceneData = field(default_factory=SceneData)
    model: NerfModel = field(default_factory=NerfModel)
    sampler: NerfSamplerConfig = field(default_factory=NerfSamplerConfig)
    optim: NerfOptim = field(default_factory=lambda: NerfOptim(lr=5e-4, betas=(0.9, 0.999), eps=1e-7))
    loop: Loop = field(default_factory=lambda: Loop(steps=200000, val_every=2500))


PRESETS: dict[str, dict] = {
    # The paper's full configuration, sized for a GPU.
    "paper": {},
    # A laptop-sized network and sampling budget, chosen on lego at 100x100 from side-by-side
    # 6-minute runs: at this resolution more, cheaper optimizer steps beat bigger batches and
    # more samples (see README "NeRF presets").
    "cpu-small": {"model.layers": 4, "model.width": 128, "model.skip_layer": 2, "model.pos_freqs": 8,
                  "model.precision": "bf16", "sampler.n_coarse": 16, "sampler.n_fine": 32, "sampler.rays": 512,
                  "optim.lr": 5e-3, "optim.lr_final": 2e-4},
}

ABLATIONS: dict[str, dict] = {  # Table 2 of the paper
    "no-pe": {"model.pos_freqs": 0, "model.dir_freqs": 0},
    "no-viewdirs": {"model.use_viewdirs": False},
    "no-hierarchical": {"sampler.n_coarse": 256, "sampler.n_fine": 0},
    "L5": {"model.pos_freqs": 5},
    "L15": {"model.pos_freqs": 15},
    "25-images": {"data.train_views": 25},
    "50-images": {"data.train_views": 50},
}


def upgrade_saved_layout(values: dict, scene_kind: str | None = None) -> dict:
    """A saved NeRF config in today's layout: the trunk's layers were `model.depth`."""
    model = values.get("model")
    if isinstance(model, dict) and "depth" in model and "layers" not in model:
        values = {**values, "model": {("layers" if k == "depth" else k): v for k, v in model.items()}}
    return values


class NerfTask(RadianceTask):
    def __init__(self, scene: Scene, config: NerfConfig, device: torch.device, comm: Comm | None = None):
        super().__init__(scene, device, normalize_dirs=False)
        self.config = config
        self.comm = comm if comm is not None else Comm()  # data-parallel workers: each takes its share of the batch
        model, sampler = config.model, config.sampler
        self.ndc = scene.forward_facing
        center = (scene.aabb[0] + scene.aabb[1]) / 2.0
        half = float(np.max(scene.aabb[1] - scene.aabb[0]) / 2.0)
        self.center = torch.tensor(center, dtype=torch.float32, device=device)
        self.inv_half = 1.0 / half
        kwargs = dict(pos_freqs=model.pos_freqs, dir_freqs=model.dir_freqs, depth=model.layers, width=model.width,
                      skip=() if model.skip_layer < 0 else (model.skip_layer,), use_viewdirs=model.use_viewdirs,
                      compute_dtype=torch.bfloat16 if model.precision == "bf16" else torch.float32)
        # the original code's regulariser for real forward-facing scenes
        self.raw_noise_std = (1.0 if self.ndc else 0.0) if sampler.raw_noise_std is None else sampler.raw_noise_std
        # rays per rendering chunk: about 2^18 samples, so a chunk of the 8x256 MLP's activations
        # stays near a gigabyte whatever the image size
        self.chunk = max(256, (1 << 18) // (sampler.n_coarse + sampler.n_fine))
        self.coarse = NeRFField(**kwargs).to(device)
        self.fine = NeRFField(**kwargs).to(device) if sampler.n_fine > 0 else None
        self.pixel_sampler = PixelSampler(scene, "train", device="cpu", normalize=False) if scene.images else None
        if self.ndc:
            first = int(scene.train_indices()[0])
            self.ndc_hw = (int(scene.cameras.height[first]), int(scene.cameras.width[first]))
            self.ndc_focal = float(scene.cameras.fx[first])

    # --- protocol -------------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        params = list(self.coarse.parameters()) + (list(self.fine.parameters()) if self.fine else [])
        return [{"params": params, "lr_scale": 1.0}]

    def lr_factor(self, step: int, progress: float) -> float:
        """Exponential decay from lr to lr_final over the run (the Trainer's base lr is optim.lr)."""
        optim = self.config.optim
        fraction = min(step / optim.decay_steps, 1.0) if optim.decay_steps else progress
        return (optim.lr_final / optim.lr) ** fraction

    def after_step(self, step: int, generator: torch.Generator) -> None:
        return None

    def state_dict(self) -> dict:
        return {"coarse": self.coarse.state_dict(), "fine": self.fine.state_dict() if self.fine else None}

    def load_state_dict(self, state: dict) -> None:
        self.coarse.load_state_dict(state["coarse"])
        if self.fine is not None:
            self.fine.load_state_dict(state["fine"])

    # --- rendering ------------------------------------------------------------------------
    def _field(self, net: NeRFField, points: torch.Tensor, viewdirs: torch.Tensor,
               generator: torch.Generator | None):
        """(sigma (R, S), rgb (R, S, 3)) at points (R, S, 3); raw-density noise when a generator is given."""
        shape = points.shape[:-1]
        pts = points.reshape(-1, 3)
        if not self.ndc:
            pts = (pts - self.center) * self.inv_half
        d = viewdirs[:, None, :].expand(*shape, 3).reshape(-1, 3)
        noise = self.raw_noise_std if generator is not None else 0.0
        sigma, rgb = net(pts, d, sigma_noise_std=noise, generator=generator)
        return sigma.reshape(shape), rgb.reshape(*shape, 3)

    def _render(self, origins, dirs, near, far, background: torch.Tensor, train: bool,
                generator: torch.Generator | None) -> tuple[RenderOutput, RenderOutput]:
        """(coarse, final) composites, the final the fine network's (the coarse one's without
        hierarchical sampling); outside training the final's depth is the distance along the
        method-frame ray (NDC depths mapped back), in training the ray parameter."""
        sampler = self.config.sampler
        viewdirs = dirs / dirs.norm(dim=-1, keepdim=True)
        world_o, world_d = origins, dirs
        if self.ndc:
            origins, dirs = ndc_rays(origins, dirs, self.ndc_hw[0], self.ndc_hw[1], self.ndc_focal, near=1.0)
            near, far = torch.zeros_like(near), torch.ones_like(far)
        t_c = stratified_samples(near, far, sampler.n_coarse, perturb=train and sampler.perturb, generator=generator)
        noise_gen = generator if train else None
        pts = origins[:, None, :] + dirs[:, None, :] * t_c[..., None]
        sigma, rgb = self._field(self.coarse, pts, viewdirs, noise_gen)
        dnorm = dirs.norm(dim=-1)
        coarse = composite_dense(sigma, rgb, t_c, dnorm, background=background)
        final = coarse
        if self.fine is not None:
            t_all = hierarchical_samples(t_c, coarse.weights.detach(), sampler.n_fine,
                                         deterministic=not (train and sampler.perturb), generator=generator)
            pts = origins[:, None, :] + dirs[:, None, :] * t_all[..., None]
            sigma, rgb = self._field(self.fine, pts, viewdirs, noise_gen)
            final = composite_dense(sigma, rgb, t_all, dnorm, background=background)
        if not train:
            final = dataclasses.replace(final, depth=self._distance(final, world_o, world_d, dnorm))
        return coarse, final

    def _distance(self, out: RenderOutput, world_o, world_d, dnorm) -> torch.Tensor:
        """Expected distance along the (method-frame) ray from the composite's expected t."""
        if not self.ndc:
            return out.depth * dnorm
        opacity = out.opacity.clamp_min(1e-10)
        return ndc_to_distance(out.depth / opacity, world_o, world_d, near=1.0) * out.opacity

    @torch.no_grad()
    def query(self, points: torch.Tensor, dirs: torch.Tensor):
        """The fine network (the coarse one without hierarchical sampling) at method-frame points."""
        if self.ndc:
            raise NgpError("this NeRF run works in NDC (forward-facing scene): its field has no world-space density")
        net = self.fine if self.fine is not None else self.coarse
        d = dirs / dirs.norm(dim=-1, keepdim=True)
        sigma, rgb = self._field(net, points.to(self.device)[:, None, :], d.to(self.device), None)
        return sigma[:, 0].cpu(), rgb[:, 0].cpu()

    @torch.no_grad()
    def render_rays(self, origins, dirs, near, far) -> RenderOutput:
        background = torch.tensor(render_color(self.scene.background), device=origins.device)
        _, final = self._render(origins, dirs, near, far, background, train=False, generator=None)
        return RenderOutput(rgb=final.rgb, depth=final.depth, opacity=final.opacity)

    def samples_per_ray(self) -> int:
        """Field evaluations per ray in training: the coarse pass, and the fine pass on all samples."""
        sampler = self.config.sampler
        return sampler.n_coarse + (sampler.n_coarse + sampler.n_fine if self.fine is not None else 0)

    def rays_per_pass(self) -> int:
        pass_samples = self.config.sampler.pass_samples or ((1 << 21) if self.device.type == "cuda" else (1 << 18))
        return max(1, pass_samples // self.samples_per_ray())

    def targets(self, batch, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(target colours, background colour per ray) of a training batch, by the scene's
        background rule (ngpkit.data.background); NeRF never randomises a fixed background."""
        bg = training_colors(self.scene.background, len(batch), generator, randomize=False, device=self.device)
        return training_targets(batch.rgba, self.scene.background, bg), bg

    def _loss(self, batch, target: torch.Tensor, bg: torch.Tensor, part: slice, generator: torch.Generator):
        """(coarse + fine MSE, fine MSE detached) on the rays `part` of the batch."""
        coarse, final = self._render(batch.origins[part], batch.directions[part], batch.near[part], batch.far[part],
                                     bg[part], train=True, generator=generator)
        mse_fine = torch.mean((final.rgb - target[part]) ** 2)
        loss = mse_fine + torch.mean((coarse.rgb - target[part]) ** 2) if self.fine is not None else mse_fine
        return loss, mse_fine.detach()

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        """Coarse + fine MSE on one batch of rays. A batch above `rays_per_pass` is rendered in
        passes; each pass's loss, weighted by its share of the rays, is backpropagated at once, so
        the summed gradient is the whole batch's while only one pass's activations are held."""
        rays = self.config.sampler.rays
        batch = self.require_pixel_sampler().sample(rays, generator).to(self.device)
        target, bg = self.targets(batch, generator)
        comm = self.comm
        if comm.distributed:  # every worker draws the global batch and keeps its share; its own stream for the rest
            part = comm.shard(rays)
            batch, target, bg = shard_dataclass(batch, part), target[part], bg[part]
            generator, rays = comm.rank_generator(generator, step), len(batch)
        chunk = self.rays_per_pass()
        split = chunk < rays
        if not split:
            loss, mse_fine = self._loss(batch, target, bg, slice(None), generator)
        else:
            loss_sum, mse_sum = 0.0, 0.0
            for start in range(0, rays, chunk):
                part = slice(start, start + chunk)
                loss, mse = self._loss(batch, target, bg, part, generator)
                share = target[part].shape[0] / rays
                (loss * share).backward()
                loss_sum += float(loss.detach()) * share
                mse_sum += float(mse) * share
            loss, mse_fine = torch.tensor(loss_sum), mse_sum
        return StepOutput(loss=loss, log={"psnr": mse_to_psnr(max(float(mse_fine), 1e-10))},
                          rays=rays, samples=rays * self.samples_per_ray(), backward_done=split)
