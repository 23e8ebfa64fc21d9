"""What NeRF and Instant-NGP share: training views, ray batches, chunked full-image renders,
validation and the evaluation protocol (DESIGN.md §3)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ngpkit.cameras import generate_rays
from ngpkit.data.scene import Cameras, Scene
from ngpkit.imsave import save_depth_png, save_png
from ngpkit.metrics import psnr, ssim


@dataclass
class RenderOutput:
    rgb: torch.Tensor  # (R, 3)
    depth: torch.Tensor  # (R,)
    opacity: torch.Tensor  # (R,)


def pick_val_views(scene: Scene, count: int) -> list[int]:
    """The first `count` views of 'val' (else 'test', else evenly spaced training views)."""
    for split in ("val", "test"):
        if split in scene.splits and len(scene.splits[split]):
            idx = scene.splits[split]
            step = max(1, len(idx) // max(count, 1))
            return [int(i) for i in idx[::step][:count]]
    idx = scene.splits["train"]
    step = max(1, len(idx) // max(count, 1))
    return [int(i) for i in idx[::step][:count]]


def image_pixels(width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates (+0.5) of a whole image in row-major order."""
    j, i = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    return i.reshape(-1).float() + 0.5, j.reshape(-1).float() + 0.5


class RadianceTask:
    """Base for radiance-field tasks. Subclasses implement `render_rays`."""

    chunk: int = 8192  # rays per rendering chunk: bounds memory for any image size

    def __init__(self, scene: Scene, device: torch.device, val_views: int = 3, normalize_dirs: bool = True):
        self.scene = scene
        self.device = device
        self.val_indices = pick_val_views(scene, val_views)
        self.normalize_dirs = normalize_dirs

    def background(self) -> tuple[float, float, float]:
        return (1.0, 1.0, 1.0) if self.scene.white_background else (0.0, 0.0, 0.0)

    def query(self, points: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density and colour of the trained field at points (method frame) seen along dirs."""
        raise NotImplementedError("subclasses query their field")

    def render_rays(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                    view: int) -> RenderOutput:
        raise NotImplementedError("subclasses render rays")

    @torch.no_grad()
    def render_camera(self, cameras: Cameras, index: int, near: float, far: float) -> dict[str, np.ndarray]:
        """Render camera `index` of `cameras` (in the method's frame) in chunks of rays, so memory stays
        bounded for any image size; returns rgb (H,W,3), depth and opacity (H,W) as numpy."""
        width, height = int(cameras.width[index]), int(cameras.height[index])
        px, py = image_pixels(width, height)
        rgb, depth, opacity = [], [], []
        for start in range(0, px.numel(), self.chunk):
            sl = slice(start, start + self.chunk)
            o, d = generate_rays(cameras, index, px[sl], py[sl], normalize=self.normalize_dirs)
            n = torch.full((o.shape[0],), float(near))
            f = torch.full((o.shape[0],), float(far))
            out = self.render_rays(o.to(self.device), d.to(self.device), n.to(self.device), f.to(self.device), index)
            rgb.append(out.rgb.float().cpu())
            depth.append(out.depth.float().cpu())
            opacity.append(out.opacity.float().cpu())
        return {
            "rgb": torch.cat(rgb).clamp(0, 1).reshape(height, width, 3).numpy(),
            "depth": torch.cat(depth).reshape(height, width).numpy(),
            "opacity": torch.cat(opacity).reshape(height, width).numpy(),
        }

    def render_view(self, scene: Scene, index: int) -> dict[str, np.ndarray]:
        """Render view `index` of `scene` with its own camera and bounds."""
        return self.render_camera(scene.cameras, index, float(scene.near[index]), float(scene.far[index]))

    def validate(self, step: int, out_dir: Path | None) -> dict[str, float]:
        values = []
        for k, index in enumerate(self.val_indices):
            out = self.render_view(self.scene, index)
            gt = self.scene.image_float(index, self.background())
            values.append(psnr(out["rgb"], gt))
            if out_dir is not None and k == 0:
                save_png(Path(out_dir) / f"{Path(self.scene.names[index]).name}.png", np.concatenate([out["rgb"], gt], 1))
        return {"psnr": float(np.mean(values))}

    def evaluate(self, scene: Scene, indices: list[int], out_dir: Path, with_lpips: bool = True) -> dict:
        """The evaluation protocol: render each view, write it beside ground truth, score it.
        LPIPS is None without its weights or for views smaller than AlexNet's 31-pixel minimum."""
        from ngpkit.lpips import MIN_SIZE, lpips_alex

        views = []
        for index in indices:
            out = self.render_view(scene, index)
            gt = scene.image_float(index, self.background())
            name = scene.names[index]
            stem = name.replace("/", "_")
            save_png(out_dir / f"{stem}.png", out["rgb"])
            save_png(out_dir / f"{stem}_gt.png", gt)
            save_depth_png(out_dir / f"{stem}_depth.png", out["depth"], out["opacity"])
            entry = {"name": name, "psnr": psnr(out["rgb"], gt), "ssim": ssim(out["rgb"], gt)}
            entry["lpips"] = lpips_alex(out["rgb"], gt) if with_lpips and min(gt.shape[:2]) >= MIN_SIZE else None
            views.append(entry)
        mean = {}
        for key in ("psnr", "ssim", "lpips"):
            vals = [v[key] for v in views if v[key] is not None]
            mean[key] = float(np.mean(vals)) if vals and len(vals) == len(views) else None
        return {"mean": mean, "views": views}


def export_box(task: RadianceTask) -> tuple[np.ndarray, np.ndarray]:
    """The region a mesh is extracted from, in the method's frame: the scene AABB."""
    return task.scene.aabb[0].astype(np.float64), task.scene.aabb[1].astype(np.float64)
