"""Image metrics of the evaluation protocol (DESIGN.md section 3): images in [0, 1], per view.

PSNR = -10 log10(MSE). SSIM (Wang et al. 2004) with an 11x11 Gaussian window, sigma = 1.5,
K = (0.01, 0.03), data range 1, population (not sample) covariance, computed per channel and
averaged. The window is applied as a 'valid' convolution (no padding), as in the TF/JAX SSIM
used by the NeRF / mip-NeRF evaluations; this equals scikit-image's
``structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
data_range=1)``, which filters with reflected borders but then crops 5 pixels from every side
before averaging. Everything is computed in float64. LPIPS lives in ngpkit.lpips.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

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
    p, g = _as_f64(pred, "ssim pred"), _as_f64(gt, "ssim gt")
    g = g.to(p.device)
    _check_pair(p, g, "ssim")
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    if p.ndim != 3:
        raise ValueError(f"ssim: expected (H, W) or (H, W, C) images, got shape {tuple(p.shape)}")
    h, w, c = p.shape
    if h < window or w < window:
        raise ValueError(f"ssim: image {h}x{w} is smaller than the {window}x{window} window")

    taps = gaussian_window(window, sigma).to(p.device)
    kx = taps.view(1, 1, 1, window).expand(c, 1, 1, window)
    ky = taps.view(1, 1, window, 1).expand(c, 1, window, 1)

    def blur(x: torch.Tensor) -> torch.Tensor:  # (1, C, H, W) -> valid separable filter
        return F.conv2d(F.conv2d(x, kx, groups=c), ky, groups=c)

    x = p.permute(2, 0, 1)[None]
    y = g.permute(2, 0, 1)[None]
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    num = (2.0 * mu_x * mu_y + c1) * (2.0 * cov + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    ssim_map = num / den  # (1, C, H - window + 1, W - window + 1)
    return float(ssim_map.mean(dim=(0, 2, 3)).mean())
