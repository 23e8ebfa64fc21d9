"""Scoring with masks (`ngpkit.data.masks`): masked pixels count in no figure.

PSNR is over the kept pixels only (of a downscaled validation render: the pixels whose every
full-resolution pixel is kept); SSIM and LPIPS, which need whole images, see the render with its masked
pixels replaced by the ground truth, so those pixels add no error.
"""

from __future__ import annotations

import numpy as np

from ngpkit.data.scene import Scene
from ngpkit.metrics import mse_to_psnr, psnr


def view_mask(scene: Scene, index: int) -> np.ndarray | None:
    """View `index`'s mask as float32 (H, W) weights (1 = kept), None when every pixel counts."""
    mask = scene.mask(index)
    return None if mask is None else mask.astype(np.float32)


def masked_psnr(pred: np.ndarray, gt: np.ndarray, weight: np.ndarray | None) -> float:
    """PSNR over the pixels with weight > 0 (all pixels when `weight` is None)."""
    if weight is None:
        return psnr(pred, gt)
    err = ((np.asarray(pred, np.float64) - np.asarray(gt, np.float64)) ** 2).mean(axis=-1)
    total = float(weight.sum())
    if total <= 0:
        return float("nan")
    return float(mse_to_psnr(float((err * weight).sum() / total)))


def fill_masked(pred: np.ndarray, gt: np.ndarray, weight: np.ndarray | None) -> np.ndarray:
    """`pred` with its masked pixels (weight 0) replaced by the ground truth (for SSIM and LPIPS)."""
    if weight is None:
        return pred
    return np.where(weight[..., None] > 0, pred, gt).astype(pred.dtype)
