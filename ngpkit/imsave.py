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


# zlib level of every PNG written: 1 instead of Pillow's 6 encodes a 1080x1920 render in 0.17 s
# instead of 0.89 (a labelled comparison 0.44 instead of 1.65) for files about a fifth larger;
# PNG is lossless either way (docs/measurements.md, "Evaluation's own time").
PNG_COMPRESS_LEVEL = 1


def save_png(path: Path, img: np.ndarray) -> None:
    """Save a float image in [0, 1] (H, W), (H, W, 3) or (H, W, 4) as PNG via a temp file + rename."""
    buf = io.BytesIO()
    Image.fromarray(to_uint8(img)).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    atomic_write_bytes(Path(path), buf.getvalue())


def depth_range(depth: np.ndarray, opacity: np.ndarray | None = None) -> tuple[float, float]:
    """The depths the colour map spans: 1st to 99th percentile of the finite (and opaque) pixels."""
    valid = np.isfinite(depth) & ((opacity > 0.5) if opacity is not None else True)
    if not valid.any():
        return 0.0, 1.0
    lo, hi = np.percentile(depth[valid], [1, 99])
    return float(lo), float(max(hi, lo + 1e-8))


def colorize_depth(depth: np.ndarray, opacity: np.ndarray | None = None, cmap: str = "turbo") -> np.ndarray:
    """Depth as a colour image (near = one end of the map); transparent pixels become white."""
    import matplotlib

    lo, hi = depth_range(depth, opacity)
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


# --- labelled comparisons -----------------------------------------------------------------------

LABEL_HEIGHT = 18  # pixels of label text above each panel
MIN_PANEL = 128  # smaller images are enlarged (nearest neighbour) so their labels fit


def _font():
    from PIL import ImageFont

    return ImageFont.load_default(size=12)


def depth_colorbar(height: int, lo: float, hi: float, cmap: str = "turbo") -> np.ndarray:
    """A vertical colour bar (far at the top, near at the bottom) labelled with the two depths it
    spans, as a float RGB image `height` pixels tall."""
    import matplotlib
    from PIL import Image, ImageDraw

    font = _font()
    labels = [f"{hi:.3g}", f"{lo:.3g}", "depth"]
    text_w = max(int(ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(t, font=font)) for t in labels)
    strip, pad = 14, 4
    canvas = Image.new("RGB", (pad + strip + pad + text_w + pad, height), "white")
    ramp = matplotlib.colormaps[cmap](np.linspace(1.0, 0.0, max(height - 2 * pad, 2)))[:, :3]
    column = (np.repeat(ramp[:, None, :], strip, axis=1) * 255 + 0.5).astype(np.uint8)
    canvas.paste(Image.fromarray(column), (pad, pad))
    draw = ImageDraw.Draw(canvas)
    x = pad + strip + pad
    draw.text((x, pad), labels[0], fill="black", font=font)
    draw.text((x, height - pad - 13), labels[1], fill="black", font=font)
    if height > 60:
        draw.text((x, height // 2 - 7), labels[2], fill="black", font=font)
    return np.asarray(canvas, dtype=np.float32) / 255.0


def _enlarged(img: np.ndarray, scale: int) -> np.ndarray:
    return img if scale == 1 else np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)


def labelled_panels(panels: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """Float RGB images side by side, each under its label (small images enlarged to MIN_PANEL)."""
    from PIL import Image, ImageDraw

    font = _font()
    scale = max(1, -(-MIN_PANEL // max(img.shape[0] for _, img in panels)))
    tiles = []
    for label, img in panels:
        rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=-1)
        tile = Image.fromarray(to_uint8(_enlarged(rgb[..., :3], scale)))
        width = max(tile.width, int(ImageDraw.Draw(tile).textlength(label, font=font)) + 8)
        framed = Image.new("RGB", (width, LABEL_HEIGHT + tile.height), "white")
        framed.paste(tile, (0, LABEL_HEIGHT))
        ImageDraw.Draw(framed).text((4, 3), label, fill="black", font=font)
        tiles.append(framed)
    gap = 6
    out = Image.new("RGB", (sum(t.width for t in tiles) + gap * (len(tiles) - 1), max(t.height for t in tiles)), "white")
    x = 0
    for tile in tiles:
        out.paste(tile, (x, 0))
        x += tile.width + gap
    return np.asarray(out, dtype=np.float32) / 255.0


def save_comparison(path: Path, gt: np.ndarray, ours: np.ndarray, depth: np.ndarray | None = None,
                    opacity: np.ndarray | None = None, ours_label: str = "ours") -> None:
    """[ground truth | ours | depth with its colour bar] under their labels, as one PNG; depth is
    the distance along each pixel's ray in the dataset's units."""
    scale = max(1, -(-MIN_PANEL // gt.shape[0]))
    panels = [("ground truth", _enlarged(gt, scale)), (ours_label, _enlarged(ours, scale))]
    if depth is not None:
        lo, hi = depth_range(depth, opacity)
        shown = _enlarged(colorize_depth(depth, opacity), scale)
        panels.append(("depth", np.concatenate([shown, depth_colorbar(shown.shape[0], lo, hi)], axis=1)))
    save_png(path, labelled_panels(panels))
