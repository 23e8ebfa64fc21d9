"""Image metrics of the evaluation protocol (docs/design.md, "Evaluation protocol"): images in [0, 1], per view.

PSNR = -10 log10(MSE). SSIM (Wang et al. 2004) with an 11x11 Gaussian window, sigma = 1.5,
K = (0.01, 0.03), data range 1, population (not sample) covariance, computed per channel and
averaged. The window is applied as a 'valid' convolution (no padding), as in the TF/JAX SSIM
used by the NeRF / mip-NeRF evaluations; this equals scikit-image's
``structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
data_range=1)``, which filters with reflected borders but then crops 5 pixels from every side
before averaging. Computed in float64 on the CPU (scipy's separable filter: several times faster
than a float64 torch convolution here). LPIPS lives in ngpkit.lpips.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from scipy.ndimage import correlate1d

ArrayLike = np.ndarray | torch.Tensor


def _as_f64(x: ArrayLike, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x)) if not isinstance(x, torch.Tensor) else x.detach()
    if not t.is_floating_point():
        raise ValueError(f"{name}: expected a float image in [0, 1], got dtype {t.dtype}")
    return t.to(torch.float64)


def _check_pair(pred: torch.Tensor, gt: torch.Tensor, fn: str) -> None:
    if pred.shape != gt.shape:
        raise ValueError(f"{fn}: pred shape {tuple(pred.shape)} != gt shape {tuple(gt.shape)}")


def mse_to_psnr(mse: float | torch.Tensor) -> float | torch.Tensor:
    """PSNR (dB) of a mean squared error for data range 1."""
    if isinstance(mse, torch.Tensor):
        return -10.0 * torch.log10(mse)
    if math.isnan(mse):
        return math.nan  # a render holding NaN scores NaN, not "identical"
    return -10.0 * math.log10(mse) if mse > 0 else math.inf


def psnr(pred: ArrayLike, gt: ArrayLike) -> float:
    """-10 log10(mean squared error) over all pixels and channels; inf for identical images."""
    p = _as_f64(pred, "psnr pred")
    g = _as_f64(gt, "psnr gt").to(p.device)
    _check_pair(p, g, "psnr")
    return float(mse_to_psnr(float(torch.mean((p - g) ** 2))))


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Normalised 1D Gaussian taps exp(-x^2 / (2 sigma^2)), x = -(size-1)/2 .. (size-1)/2."""
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2.0
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _valid_blur(x: np.ndarray, taps: np.ndarray, axis: int) -> np.ndarray:
    """Correlate along ``axis`` with ``taps`` and keep only the outputs whose window fits ('valid')."""
    r = len(taps) // 2
    out = correlate1d(x, taps, axis=axis, mode="nearest")
    return out.take(np.arange(r, x.shape[axis] - r), axis=axis)


def _blurred_moments(stack: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """The separable 'valid' blur of each image moment of `stack` (M, H, W, C) along H and W, the
    moments shared by one thread per core: scipy's filters release the GIL, and each moment's
    numbers are the same whichever thread filters it (a 1080x1920 view's SSIM took 4.9 s on one)."""
    def blur(part: np.ndarray) -> np.ndarray:
        return _valid_blur(_valid_blur(part, taps, 1), taps, 2)

    workers = min(torch.get_num_threads(), stack.shape[0])
    if workers < 2:
        return blur(stack)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return np.concatenate(list(pool.map(blur, np.split(stack, stack.shape[0]))))


def ssim(
    pred: ArrayLike,
    gt: ArrayLike,
    window: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
    data_range: float = 1.0,
) -> float:
    """Mean SSIM of two (H, W) or (H, W, C) images (channel mean of the per-channel means)."""
    p, g = _as_f64(pred, "ssim pred").cpu().numpy(), _as_f64(gt, "ssim gt").cpu().numpy()
    if p.shape != g.shape:
        raise ValueError(f"ssim: pred shape {p.shape} != gt shape {g.shape}")
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    if p.ndim != 3:
        raise ValueError(f"ssim: expected (H, W) or (H, W, C) images, got shape {p.shape}")
    h, w, _ = p.shape
    if window % 2 != 1 or h < window or w < window:
        raise ValueError(f"ssim: image {h}x{w} is smaller than the {window}x{window} window (window must be odd)")

    taps = gaussian_window(window, sigma).numpy()
    stack = np.stack([p, g, p * p, g * g, p * g])  # (5, H, W, C): one separable filter for all moments
    mu_x, mu_y, e_xx, e_yy, e_xy = _blurred_moments(stack, taps)
    var_x, var_y, cov = e_xx - mu_x**2, e_yy - mu_y**2, e_xy - mu_x * mu_y
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    num = (2.0 * mu_x * mu_y + c1) * (2.0 * cov + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    ssim_map = num / den  # (H - window + 1, W - window + 1, C)
    return float(ssim_map.mean(axis=(0, 1)).mean())
