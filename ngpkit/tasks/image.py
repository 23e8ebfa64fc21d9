"""Image fitting (Instant-NGP §5.1): learn uv -> RGB of one (possibly huge) image.

Each step draws `batch` continuous coordinates uniformly in [0, 1]^2, looks up bilinearly
interpolated targets (the four neighbouring pixels are gathered from the compact uint8 / float16
image, only the batch is converted to float), and minimises the L2 loss of an `ImageField`.
The RGB channels are fitted; alpha, where present, is ignored (the paper fits RGB).

Metrics: PSNR = −10 log10(MSE) over pixel centres and RGB channels, with prediction and target
clipped to [0, 1]. 8-bit images are compared in their stored (sRGB-encoded) values / 255; EXR
images on their linear values clipped to [0, 1] (`psnr`); their PNG outputs are tone mapped with
the sRGB curve, and `psnr_display` reports the PSNR of those encoded values as well. Images above
`val_max_pixels` are scored on a fixed random subset of pixel centres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ngpkit.errors import NgpError
from ngpkit.fields.image import ImageField
from ngpkit.imageio_utils import StoredImage, read_image, to_display, write_png
from ngpkit.ops.mlp import resolve_precision
from ngpkit.train import StepOutput


@dataclass
class ImageConfig:
    """Model and sampling settings of an image fit (saved in the run's config.json)."""

    image: str = ""
    n_levels: int = 16
    n_features: int = 2
    log2_T: int = 22
    n_min: int = 16
    n_max: int = 0  # 0: the image's larger side (one finest-level cell per pixel)
    hidden: int = 64
    n_hidden: int = 2
    batch: int = 1 << 16
    precision: str = "auto"  # auto: bf16 matmuls where the CPU has AMX, else fp32
    decay_start: float = 0.5  # fraction of the budget after which the lr decays exponentially ...
    decay_final: float = 0.1  # ... to this factor at the end (1: constant lr)
    crop: tuple[float, float, float] = (0.4375, 0.4375, 0.125)  # zoom crop: left, top, size (fractions)
    crop_zoom: int = 4
    val_max_pixels: int = 1 << 22
    render_chunk: int = 1 << 18


def make_field(config: ImageConfig, width: int, height: int) -> ImageField:
    """The field an image fit of a width × height image trains (n_max 0: the larger side)."""
    n_max = config.n_max or max(width, height)
    n_min = min(config.n_min, n_max)
    return ImageField(3, config.n_levels, config.n_features, config.log2_T, n_min, n_max,
                      config.hidden, config.n_hidden, resolve_precision(config.precision))


def bilinear_sample(pixels: torch.Tensor, uv: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """Bilinear lookup of an (H, W, C) image (any dtype) at uv (N, 2) in [0, 1]^2 -> float32 (N, C).

    Pixel (i, j) sits at ((i + 0.5) / W, (j + 0.5) / H); outside the outermost centres the
    border pixels are extended (clamp to edge). Only the 4·N gathered values become float.
    """
    h, w, c = pixels.shape
    flat = pixels.reshape(h * w, c)
    x = uv[:, 0].float() * w - 0.5
    y = uv[:, 1].float() * h - 0.5
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0 = x0f.long().clamp(0, w - 1)
    x1 = (x0f.long() + 1).clamp(0, w - 1)
    y0 = y0f.long().clamp(0, h - 1) * w
    y1 = (y0f.long() + 1).clamp(0, h - 1) * w

    def gather(idx: torch.Tensor) -> torch.Tensor:
        return _gather_rows(flat, idx).float()

    top = gather(y0 + x0) * (1 - fx) + gather(y0 + x1) * fx
    bottom = gather(y1 + x0) * (1 - fx) + gather(y1 + x1) * fx
    out = top * (1 - fy) + bottom * fy
    return out * scale if scale != 1.0 else out


_ROW_TYPES = {2: torch.int16, 4: torch.int32, 8: torch.int64}


def _gather_rows(flat: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """flat[idx] for an (M, C) tensor; rows of 2, 4 or 8 bytes are gathered as single integers,
    which is several times faster than a row gather of small float16 / uint8 rows."""
    c = flat.shape[1]
    as_int = _ROW_TYPES.get(c * flat.element_size())
    if as_int is None or not flat.is_contiguous():
        return flat.index_select(0, idx)
    return flat.view(as_int).reshape(-1).index_select(0, idx).view(flat.dtype).reshape(-1, c)


def pack_rgb(image: StoredImage) -> torch.Tensor:
    """(H, W, 4) tensor whose first three channels are the image's RGB, in the storage dtype, so
    a pixel is one 4- or 8-byte word for `bilinear_sample` (still compact: no float32 copy).
    RGBA storage is used as it is (the alpha channel is never read); otherwise the 4th is zero."""
    px = image.pixels
    if px.shape[2] == 4 and px.flags.c_contiguous and px.flags.writeable:
        return torch.from_numpy(px)
    out = np.zeros((image.height, image.width, 4), dtype=px.dtype)
    out[..., :3] = image.rgb()
    return torch.from_numpy(out)


def pixel_centres(width: int, height: int, rows: slice | None = None) -> torch.Tensor:
    """uv of the pixel centres of a width × height raster (optionally only some rows), row-major."""
    r = range(height)[rows] if rows is not None else range(height)
    ys = (torch.arange(r.start, r.stop, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(width, dtype=torch.float32) + 0.5) / width
    return torch.stack([xs.repeat(len(ys)), ys.repeat_interleave(width)], dim=1)


def budget_decay(progress: float, start: float, final: float) -> float:
    """1 until `start` of the budget, then exponential down to `final` at its end."""
    if progress <= start or final >= 1.0:
        return 1.0
    return final ** min(1.0, (progress - start) / max(1e-9, 1.0 - start))


def _srgb(x: torch.Tensor) -> torch.Tensor:
    """The sRGB transfer curve on values in [0, 1] (as ngpkit.imageio_utils.srgb_encode)."""
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def psnr_from_mse(mse: float) -> float:
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)


class ImageTask:
    """Task protocol implementation for the generic Trainer."""

    def __init__(self, config: ImageConfig, image: StoredImage | None = None, device: str | torch.device = "cpu"):
        self.config = config
        self.image = image if image is not None else read_image(config.image)
        self.device = torch.device(device)
        self.pixels = pack_rgb(self.image).to(self.device)  # compact dtype, (H, W, 4): RGB + unused
        self.scale = self.image.scale
        self.field = make_field(config, self.image.width, self.image.height).to(self.device)

    # --- Task protocol -------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        return [{"params": list(self.field.encoding.parameters())}, {"params": list(self.field.mlp.parameters())}]

    def lr_factor(self, step: int, progress: float) -> float:
        return budget_decay(progress, self.config.decay_start, self.config.decay_final)

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        uv = torch.rand(self.config.batch, 2, generator=generator).to(self.device)
        target = bilinear_sample(self.pixels, uv, self.scale)[:, :3]
        pred = self.field(uv)
        loss = torch.mean((pred - target) ** 2)
        with torch.no_grad():
            mse = float(torch.mean((pred.clamp(0, 1) - target.clamp(0, 1)) ** 2))
        return StepOutput(loss=loss, log={"psnr": psnr_from_mse(mse)}, rays=uv.shape[0], samples=uv.shape[0])

    def after_step(self, step: int, generator: torch.Generator) -> None:
        return None

    @torch.no_grad()
    def validate(self, step: int, out_dir: Path | None) -> dict[str, float]:
        metrics = self.psnr_metrics()
        if out_dir is not None:
            out_dir = Path(out_dir)
            write_png(out_dir / "crop_comparison.png", self.crop_comparison())
        return metrics

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])

    # --- evaluation and rendering ------------------------------------------------------------
    def predict(self, uv: torch.Tensor) -> torch.Tensor:
        return predict(self.field, uv, self.config.render_chunk)

    @torch.no_grad()
    def psnr(self) -> float:
        return self.psnr_metrics()["psnr"]

    @torch.no_grad()
    def psnr_metrics(self) -> dict[str, float]:
        """PSNR of the reconstruction at the pixel centres (all of them, or a fixed subset).

        `psnr` compares the stored values clipped to [0, 1] (linear ones for EXR); for linear
        images `psnr_display` also compares their sRGB encodings (what the PNG outputs show).
        """
        h, w = self.image.height, self.image.width
        flat = self.pixels.reshape(h * w, 4)[:, :3]
        linear = self.image.linear
        sums = {"psnr": 0.0, "psnr_display": 0.0}
        count = 0

        def accumulate(pred: torch.Tensor, target: torch.Tensor) -> None:
            nonlocal count
            sums["psnr"] += float(((pred - target) ** 2).sum(dtype=torch.float64))
            if linear:
                sums["psnr_display"] += float(((_srgb(pred) - _srgb(target)) ** 2).sum(dtype=torch.float64))
            count += target.numel()

        if h * w <= self.config.val_max_pixels:
            rows_per_chunk = max(1, self.config.render_chunk // w)
            for r0 in range(0, h, rows_per_chunk):
                rows = slice(r0, min(h, r0 + rows_per_chunk))
                pred = self.predict(pixel_centres(w, h, rows)).clamp(0, 1)
                target = (flat[rows.start * w : rows.stop * w].float().cpu() * self.scale).clamp(0, 1)
                accumulate(pred, target)
        else:
            g = torch.Generator().manual_seed(1234)
            idx = torch.randint(0, h * w, (self.config.val_max_pixels,), generator=g)
            uv = torch.stack([((idx % w).float() + 0.5) / w, ((idx // w).float() + 0.5) / h], dim=1)
            pred = self.predict(uv).clamp(0, 1)
            target = (flat.index_select(0, idx.to(flat.device)).float().cpu() * self.scale).clamp(0, 1)
            accumulate(pred, target)
        out = {"psnr": psnr_from_mse(sums["psnr"] / count)}
        if linear:
            out["psnr_display"] = psnr_from_mse(sums["psnr_display"] / count)
        return out

    def render(self, width: int, height: int, dtype=np.uint8) -> np.ndarray:
        return render_image(self.field, width, height, self.image.linear, self.config.render_chunk, dtype)

    def crop_box(self) -> tuple[int, int, int]:
        """The zoom crop in source pixels: left, top, size (clamped into the image)."""
        h, w = self.image.height, self.image.width
        fx, fy, fs = self.config.crop
        size = max(1, min(int(round(fs * min(w, h))), w, h))
        left = min(max(0, int(round(fx * w))), w - size)
        top = min(max(0, int(round(fy * h))), h - size)
        return left, top, size

    @torch.no_grad()
    def crop_comparison(self) -> np.ndarray:
        """[reconstruction | original] of the crop, zoomed crop_zoom× (field at the finer pixel
        centres; the original with nearest-neighbour upscaling), as uint8 (S, 2S + gap, 3)."""
        left, top, size = self.crop_box()
        zoom = max(1, self.config.crop_zoom)
        h, w = self.image.height, self.image.width
        n = size * zoom
        t = (torch.arange(n, dtype=torch.float32) + 0.5) / zoom
        xs = (left + t) / w
        ys = (top + t) / h
        uv = torch.stack([xs.repeat(n), ys.repeat_interleave(n)], dim=1)
        recon = to_display(self.predict(uv).reshape(n, n, 3).numpy(), self.image.linear)
        src = self.pixels[top : top + size, left : left + size, :3].float().cpu().numpy() * self.scale
        orig = to_display(np.repeat(np.repeat(src, zoom, axis=0), zoom, axis=1), self.image.linear)
        gap = np.full((n, max(2, n // 64), 3), 255, dtype=np.uint8)
        return np.concatenate([recon, gap, orig], axis=1)


@torch.no_grad()
def predict(field: ImageField, uv: torch.Tensor, chunk: int = 1 << 18) -> torch.Tensor:
    """Field values at uv, evaluated in chunks: float32 (N, 3) on the CPU."""
    device = next(field.parameters()).device
    out = [field(part.to(device)).cpu() for part in uv.split(chunk)]
    return torch.cat(out) if out else torch.zeros(0, 3)


@torch.no_grad()
def render_image(field: ImageField, width: int, height: int, linear: bool, chunk: int = 1 << 18,
                 dtype=np.uint8) -> np.ndarray:
    """A width × height rendering at pixel centres, chunked by rows: uint8 display values (PNG;
    linear data tone mapped) or the raw values in `dtype` (e.g. float16 for EXR)."""
    if width < 1 or height < 1:
        raise NgpError(f"render size must be positive, got {width}x{height}")
    out = np.empty((height, width, 3), dtype=dtype)
    rows_per_chunk = max(1, chunk // width)
    for r0 in range(0, height, rows_per_chunk):
        rows = slice(r0, min(height, r0 + rows_per_chunk))
        values = predict(field, pixel_centres(width, height, rows), chunk).reshape(-1, width, 3).numpy()
        out[rows] = to_display(values, linear) if dtype == np.uint8 else values.astype(dtype)
    return out
