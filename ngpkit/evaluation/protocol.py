"""Scoring rendered views against ground truth: PSNR, SSIM and LPIPS per view and their means,
with the renders written beside the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngpkit.data.scene import Scene
from ngpkit.distributed import Comm
from ngpkit.evaluation.masks import fill_masked, masked_psnr, view_mask
from ngpkit.evaluation.views import HeldOut
from ngpkit.imsave import save_comparison, save_depth_png, save_png
from ngpkit.metrics import ssim

SSIM_WINDOW = 11

PROTOCOL = ("Held-out views (the dataset's val or test split; figures on training views are labelled so), "
            "rendered images in [0, 1] against the ground truth composited by the scene's background rule "
            "(white for Blender data); PSNR = -10 log10(MSE) per view, averaged over views; SSIM with an 11x11 "
            "Gaussian window, sigma = 1.5, K = (0.01, 0.03), per channel and averaged; LPIPS with the AlexNet "
            "backbone where its weights are present. Masked pixels (a scene's per-image masks) count in no "
            "figure: PSNR is over the kept pixels, SSIM and LPIPS see the masked pixels filled with the ground "
            "truth. Methods with per-image appearance embeddings render every held-out view with the mean of "
            "the training images' embeddings (reported as 'appearance'); pose corrections learned in training "
            "(model.pose_refine) apply to training images only, so held-out views are rendered with their "
            "given poses. 'near_weight' (the floater report) is the share of a view's rendered weight closer "
            "than a tenth of its depth range (near + 0.1 (far - near), on every 4th pixel of each row and "
            "column). Validation during training scores a "
            "few views of the same split (PSNR only; under --max-minutes at a downscale that keeps one round "
            "within 5% of the budget, recorded as 'downscale'); `ngp eval` applies the full protocol to a "
            "whole split at full resolution.")


def _rendered(task, scene: Scene, index: int) -> dict:
    """`task.render_view` with the floater report (`near_weight`: the share of the rendered
    weight closer than a tenth of the view's depth range) where the task gives one."""
    out = task.render_view(scene, index)
    share = getattr(task, "near_weight_share", None)
    out["near_weight"] = share(scene, index, out["opacity"]) if share is not None else None
    return out


def evaluate_views(task, scene: Scene, views: HeldOut, out_dir: Path, with_lpips: bool = True,
                   comm: Comm | None = None) -> dict | None:
    """Render each view with `task.render_view`, write it (and its ground truth, depth, and the
    labelled comparison of all three with a depth colour bar) to `out_dir`, score it. SSIM is None
    for views smaller than its 11x11 window, LPIPS without its weights or for views smaller than
    AlexNet's 31-pixel minimum. Data-parallel workers (`comm`, ngpkit.distributed; default one
    process) render their share of the views; rank 0 gathers, writes and scores them all and the
    others return None."""
    from ngpkit.lpips import MIN_SIZE, lpips_alex

    scored = []
    comm = comm if comm is not None else Comm()
    for index, out in comm.sharded_map(lambda i: _rendered(task, scene, i), views.indices):
        gt = scene.image_float(index)
        name = scene.names[index]
        stem = name.replace("/", "_")
        save_png(out_dir / f"{stem}.png", out["rgb"])
        save_png(out_dir / f"{stem}_gt.png", gt)
        save_depth_png(out_dir / f"{stem}_depth.png", out["depth"], out["opacity"])
        small = min(gt.shape[:2]) < SSIM_WINDOW
        mask = view_mask(scene, index)
        whole = fill_masked(out["rgb"], gt, mask)  # masked pixels add no error to SSIM and LPIPS
        entry = {"name": name, "psnr": masked_psnr(out["rgb"], gt, mask), "ssim": None if small else ssim(whole, gt)}
        save_comparison(out_dir / f"{stem}_compare.png", gt, out["rgb"], out["depth"], out["opacity"],
                        f"ours, {entry['psnr']:.2f} dB")
        entry["lpips"] = lpips_alex(whole, gt) if with_lpips and min(gt.shape[:2]) >= MIN_SIZE else None
        entry["near_weight"] = out.get("near_weight")
        scored.append(entry)
    if not comm.is_main:
        return None
    mean = {}
    for key in ("psnr", "ssim", "lpips", "near_weight"):
        vals = [v[key] for v in scored if v[key] is not None]
        mean[key] = float(np.mean(vals)) if vals and len(vals) == len(scored) else None
    return {"split": views.split, "label": views.label, "held_out": views.honest, "mean": mean, "views": scored,
            "protocol": PROTOCOL, "appearance": getattr(task, "appearance_protocol", None)}
