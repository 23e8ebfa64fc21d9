"""Scoring rendered views against ground truth: PSNR, SSIM and LPIPS per view and their means,
with the renders written beside the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngpkit.data.scene import Scene
from ngpkit.evaluation.views import HeldOut
from ngpkit.imsave import save_comparison, save_depth_png, save_png
from ngpkit.metrics import psnr, ssim

SSIM_WINDOW = 11

PROTOCOL = ("Held-out views (the dataset's val or test split; figures on training views are labelled so), "
            "rendered images in [0, 1] against the ground truth composited by the scene's background rule "
            "(white for Blender data); PSNR = -10 log10(MSE) per view, averaged over views; SSIM with an 11x11 "
            "Gaussian window, sigma = 1.5, K = (0.01, 0.03), per channel and averaged; LPIPS with the AlexNet "
            "backbone where its weights are present. Validation during training scores a few views of the "
            "same split (PSNR only); `ngp eval` applies the full protocol to a whole split.")


def evaluate_views(task, scene: Scene, views: HeldOut, out_dir: Path, with_lpips: bool = True) -> dict:
    """Render each view with `task.render_view`, write it (and its ground truth, depth, and the
    labelled comparison of all three with a depth colour bar) to `out_dir`, score it. SSIM is None
    for views smaller than its 11x11 window, LPIPS without its weights or for views smaller than
    AlexNet's 31-pixel minimum."""
    from ngpkit.lpips import MIN_SIZE, lpips_alex

    scored = []
    for index in views.indices:
        out = task.render_view(scene, index)
        gt = scene.image_float(index)
        name = scene.names[index]
        stem = name.replace("/", "_")
        save_png(out_dir / f"{stem}.png", out["rgb"])
        save_png(out_dir / f"{stem}_gt.png", gt)
        save_depth_png(out_dir / f"{stem}_depth.png", out["depth"], out["opacity"])
        small = min(gt.shape[:2]) < SSIM_WINDOW
        entry = {"name": name, "psnr": psnr(out["rgb"], gt), "ssim": None if small else ssim(out["rgb"], gt)}
        save_comparison(out_dir / f"{stem}_compare.png", gt, out["rgb"], out["depth"], out["opacity"],
                        f"ours, {entry['psnr']:.2f} dB")
        entry["lpips"] = lpips_alex(out["rgb"], gt) if with_lpips and min(gt.shape[:2]) >= MIN_SIZE else None
        scored.append(entry)
    mean = {}
    for key in ("psnr", "ssim", "lpips"):
        vals = [v[key] for v in scored if v[key] is not None]
        mean[key] = float(np.mean(vals)) if vals and len(vals) == len(scored) else None
    return {"split": views.split, "label": views.label, "held_out": views.honest, "mean": mean, "views": scored,
            "protocol": PROTOCOL}
