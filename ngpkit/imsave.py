"""Writing result images (PNG, atomically) and colour-mapping depth."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.runio import atomic_write_bytes


def to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def save_png(path: Path, img: np.ndarray) -> None:
    """Save a float image in [0, 1] (H, W), (H, W, 3) or (H, W, 4) as PNG via a temp file + rename."""
    buf = io.BytesIO()
    Image.fromarray(to_uint8(img)).save(buf, format="PNG")
    atomic_write_bytes(Path(path), buf.getvalue())


def colorize_depth(depth: np.ndarray, opacity: np.ndarray | None = None, cmap: str = "turbo") -> np.ndarray:
    """Depth as a colour image (near = one end of the map); transparent pixels become white."""
    import matplotlib

    valid = np.isfinite(depth) & ((opacity > 0.5) if opacity is not None else True)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
    else:
        lo, hi = 0.0, 1.0
    norm = np.clip((depth - lo) / max(hi - lo, 1e-8), 0, 1)
    rgb = matplotlib.colormaps[cmap](norm)[..., :3]
    if opacity is not None:
        a = np.clip(opacity, 0, 1)[..., None]
        rgb = rgb * a + (1 - a)
    return rgb.astype(np.float32)


def save_depth_png(path: Path, depth: np.ndarray, opacity: np.ndarray | None = None) -> None:
    save_png(path, colorize_depth(depth, opacity))
