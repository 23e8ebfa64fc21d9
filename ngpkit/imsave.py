"""Writing result images (PNG, atomically), colour-mapping depth, and the images of one render
(rgb / depth / opacity) as shown in videos and the viewer."""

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


class DepthColors:
    """Depth -> colour with a range fixed by the first frame (1st-99th percentile of its opaque
    pixels), so every frame of a path uses the same colours for the same depth."""

    def __init__(self, cmap: str = "turbo"):
        import matplotlib

        self.cmap = matplotlib.colormaps[cmap]
        self.range: tuple[float, float] | None = None

    def __call__(self, depth: np.ndarray, opacity: np.ndarray) -> np.ndarray:
        if self.range is None:
            valid = np.isfinite(depth) & (opacity > 0.5)
            lo, hi = np.percentile(depth[valid], [1, 99]) if valid.any() else (0.0, 1.0)
            self.range = (float(lo), float(max(hi, lo + 1e-8)))
        lo, hi = self.range
        rgb = self.cmap(np.clip((np.nan_to_num(depth) - lo) / (hi - lo), 0.0, 1.0))[..., :3]
        a = np.clip(opacity, 0.0, 1.0)[..., None]
        return (rgb * a + (1.0 - a)).astype(np.float32)


def frame_images(out: dict[str, np.ndarray], outputs: list[str], depth_colors: DepthColors) -> dict[str, np.ndarray]:
    """Float RGB images in [0, 1] (H, W, 3) for the requested outputs of one render."""
    images = {}
    for name in outputs:
        if name == "rgb":
            images[name] = out["rgb"]
        elif name == "depth":
            images[name] = depth_colors(out["depth"], out["opacity"])
        else:
            images[name] = np.repeat(np.clip(out["opacity"], 0, 1)[..., None], 3, axis=-1)
    return images
