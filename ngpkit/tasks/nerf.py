"""NeRF as in Mildenhall et al. (2020): frequency encoding, 8x256 MLP, coarse + fine
hierarchical sampling, coarse + fine MSE, Adam with exponential decay 5e-4 -> 5e-5.

Points are fed to the encoding in the scene's normalised frame: Blender-like scenes divided by
the AABB's half-extent (so the object lies in [-1, 1]^3, as the paper's γ assumes), forward-facing
scenes in NDC (already in [-1, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ngpkit.cameras import ndc_rays
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.fields.nerf import NeRFField
from ngpkit.render.dense import composite
from ngpkit.samplers.pdf import hierarchical_samples
from ngpkit.samplers.stratified import stratified_samples
from ngpkit.tasks.radiance import RadianceTask, RenderOutput
from ngpkit.train import StepOutput


@dataclass
class NerfConfig:
    """The paper's configuration; presets and ablation flags change individual fields."""

    pos_freqs: int = 10  # L for x (0 = no positional encoding)
    dir_freqs: int = 4  # L for d
    depth: int = 8
    width: int = 256
    skip_layer: int = 4  # input joined to the 5th layer's activation (the original code's skips=[4]); -1: none
    use_viewdirs: bool = True
    n_coarse: int = 64
    n_fine: int = 128  # 0 = no hierarchical sampling
    rays: int = 4096
    lr: float = 5e-4
    lr_final: float = 5e-5
    decay_steps: int | None = None  # None: decay over the run's budget (steps or minutes)
    perturb: bool = True
    train_views: int | None = None  # the "fewer images" ablation (25 / 50)
    raw_noise_std: float | None = None  # N(0, std^2) on raw density in training; None: 1 in NDC, else 0
    bf16: bool = False  # run the MLPs in bfloat16 (fp32 master weights; CPU AMX); fp32 when False
    # samples per forward/backward pass in training: a larger batch is split into passes whose
    # gradients are summed (the same update, bounded memory); None: 2^18 on a CPU (about 5 GB for
    # the 8x256 network), 2^21 on CUDA
    pass_samples: int | None = None
    val_views: int = 3
    tags: list[str] = field(default_factory=list)  # the preset and ablations this config came from


PRESETS: dict[str, dict] = {
    # The paper's full configuration, sized for a GPU.
    "paper": {},
    # A laptop-sized network and sampling budget (see README).
    # Chosen on lego at 100x100 from side-by-side 6-minute runs: at this resolution more, cheaper
    # optimizer steps beat bigger batches and more samples (see README "NeRF presets").
    "cpu-small": {"depth": 4, "width": 128, "skip_layer": 2, "n_coarse": 16, "n_fine": 32, "rays": 512,
                  "lr": 5e-3, "lr_final": 2e-4, "bf16": True, "pos_freqs": 8},
}

ABLATIONS: dict[str, dict] = {
    "no-pe": {"pos_freqs": 0, "dir_freqs": 0},
    "no-viewdirs": {"use_viewdirs": False},
    "no-hierarchical": {"n_coarse": 256, "n_fine": 0},
    "L5": {"pos_freqs": 5},
    "L15": {"pos_freqs": 15},
    "25-images": {"train_views": 25},
    "50-images": {"train_views": 50},
}


def limit_train_views(scene: Scene, count: int | None) -> Scene:
    """Keep `count` evenly spaced training views (the paper's 25 / 50 image ablations)."""
    if not count:
        return scene
    import dataclasses

    train = scene.splits["train"]
    keep = train[np.linspace(0, len(train) - 1, min(count, len(train))).round().astype(np.int64)]
    splits = dict(scene.splits)
    splits["train"] = np.unique(keep)
    return dataclasses.replace(scene, splits=splits)


class NerfTask(RadianceTask):
    def __init__(self, scene: Scene, config: NerfConfig, device: torch.device):
        scene = limit_train_views(scene, config.train_views)
        super().__init__(scene, device, val_views=config.val_views, normalize_dirs=False)
        self.config = config
        self.ndc = scene.forward_facing
        center = (scene.aabb[0] + scene.aabb[1]) / 2.0
        half = float(np.max(scene.aabb[1] - scene.aabb[0]) / 2.0)
        self.center = torch.tensor(center, dtype=torch.float32, device=device)
        self.inv_half = 1.0 / half
        kwargs = dict(pos_freqs=config.pos_freqs, dir_freqs=config.dir_freqs, depth=config.depth,
                      width=config.width, skip=() if config.skip_layer < 0 else (config.skip_layer,), use_viewdirs=config.use_viewdirs,
                      compute_dtype=torch.bfloat16 if config.bf16 else torch.float32)
        # the original code's regulariser for real (LLFF) scenes
        self.raw_noise_std = (1.0 if self.ndc else 0.0) if config.raw_noise_std is None else config.raw_noise_std
        # rays per rendering chunk: about 2^18 samples, so a chunk of the 8x256 MLP's activations
        # stays near a gigabyte whatever the image size
        self.chunk = max(256, (1 << 18) // (config.n_coarse + config.n_fine))
        self.coarse = NeRFField(**kwargs).to(device)
        self.fine = NeRFField(**kwargs).to(device) if config.n_fine > 0 else None
        self.sampler = PixelSampler(scene, "train", device="cpu", normalize=False)
        if self.ndc:
            first = int(scene.splits["train"][0])
            self.ndc_hw = (int(scene.cameras.height[first]), int(scene.cameras.width[first]))
            self.ndc_focal = float(scene.cameras.fx[first])

    # --- protocol -------------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        params = list(self.coarse.parameters()) + (list(self.fine.parameters()) if self.fine else [])
        return [{"params": params, "lr_scale": 1.0}]

    def lr_factor(self, step: int, progress: float) -> float:
        """Exponential decay from lr to lr_final over the run (the Trainer's base lr is cfg.lr)."""
        cfg = self.config
        fraction = min(step / cfg.decay_steps, 1.0) if cfg.decay_steps else progress
        return (cfg.lr_final / cfg.lr) ** fraction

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

    def _render(self, origins, dirs, near, far, train: bool, generator: torch.Generator | None) -> dict:
        cfg = self.config
        viewdirs = dirs / dirs.norm(dim=-1, keepdim=True)
        if self.ndc:
            origins, dirs = ndc_rays(origins, dirs, self.ndc_hw[0], self.ndc_hw[1], self.ndc_focal, near=1.0)
            near, far = torch.zeros_like(near), torch.ones_like(far)
        white = self.scene.white_background
        t_c = stratified_samples(near, far, cfg.n_coarse, perturb=train and cfg.perturb, generator=generator)
        noise_gen = generator if train else None
        pts = origins[:, None, :] + dirs[:, None, :] * t_c[..., None]
        sigma, rgb = self._field(self.coarse, pts, viewdirs, noise_gen)
        dnorm = dirs.norm(dim=-1)
        coarse = composite(sigma, rgb, t_c, dnorm, white_background=white)
        if self.fine is None:
            return {"coarse": coarse, "final": coarse}
        t_all = hierarchical_samples(t_c, coarse["weights"].detach(), cfg.n_fine,
                                     deterministic=not (train and cfg.perturb), generator=generator)
        pts = origins[:, None, :] + dirs[:, None, :] * t_all[..., None]
        sigma, rgb = self._field(self.fine, pts, viewdirs, noise_gen)
        fine = composite(sigma, rgb, t_all, dnorm, white_background=white)
        return {"coarse": coarse, "final": fine}

    @torch.no_grad()
    def query(self, points: torch.Tensor, dirs: torch.Tensor):
        """The fine network (the coarse one without hierarchical sampling) at world points."""
        if self.ndc:
            from ngpkit.errors import NgpError

            raise NgpError("this NeRF run works in NDC (forward-facing scene): its field has no world-space density")
        net = self.fine if self.fine is not None else self.coarse
        d = dirs / dirs.norm(dim=-1, keepdim=True)
        sigma, rgb = self._field(net, points.to(self.device)[:, None, :], d.to(self.device), None)
        return sigma[:, 0].cpu(), rgb[:, 0].cpu()

    def render_rays(self, origins, dirs, near, far, view: int) -> RenderOutput:
        out = self._render(origins, dirs, near, far, train=False, generator=None)["final"]
        return RenderOutput(rgb=out["rgb"], depth=out["depth"], opacity=out["opacity"])

    def samples_per_ray(self) -> int:
        """Field evaluations per ray in training: the coarse pass, and the fine pass on all samples."""
        cfg = self.config
        return cfg.n_coarse + (cfg.n_coarse + cfg.n_fine if self.fine is not None else 0)

    def rays_per_pass(self) -> int:
        budget = self.config.pass_samples or ((1 << 21) if self.device.type == "cuda" else (1 << 18))
        return max(1, budget // self.samples_per_ray())

    def _loss(self, batch, target: torch.Tensor, part: slice, generator: torch.Generator):
        """(coarse + fine MSE, fine MSE detached) on the rays `part` of the batch."""
        out = self._render(batch.origins[part], batch.directions[part], batch.near[part], batch.far[part],
                           train=True, generator=generator)
        mse_fine = torch.mean((out["final"]["rgb"] - target[part]) ** 2)
        loss = mse_fine + torch.mean((out["coarse"]["rgb"] - target[part]) ** 2) if self.fine is not None else mse_fine
        return loss, mse_fine.detach()

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        """Coarse + fine MSE on one batch of rays. A batch above `rays_per_pass` is rendered in
        passes; each pass's loss, weighted by its share of the rays, is backpropagated at once, so
        the summed gradient is the whole batch's while only one pass's activations are held."""
        cfg = self.config
        batch = self.sampler.sample(cfg.rays, generator).to(self.device)
        target = batch.rgba[:, :3]
        if self.scene.white_background:
            target = target * batch.rgba[:, 3:4] + (1.0 - batch.rgba[:, 3:4])
        chunk = self.rays_per_pass()
        split = chunk < cfg.rays
        if not split:
            loss, mse_fine = self._loss(batch, target, slice(None), generator)
        else:
            loss_sum, mse_sum = 0.0, 0.0
            for start in range(0, cfg.rays, chunk):
                part = slice(start, start + chunk)
                loss, mse = self._loss(batch, target, part, generator)
                share = target[part].shape[0] / cfg.rays
                (loss * share).backward()
                loss_sum += float(loss.detach()) * share
                mse_sum += float(mse) * share
            loss, mse_fine = torch.tensor(loss_sum), mse_sum
        return StepOutput(loss=loss, log={"psnr": float(-10.0 * math.log10(max(float(mse_fine), 1e-10)))},
                          rays=cfg.rays, samples=cfg.rays * self.samples_per_ray(), backward_done=split)
