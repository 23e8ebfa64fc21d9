"""Image fitting (Instant-NGP §5.1): learn uv -> RGB of one (possibly huge) image.

Each step draws `batch` continuous coordinates uniformly in [0, 1]^2, looks up bilinearly
interpolated targets (the four neighbouring pixels are gathered from the compact uint8 / float16
image, only the batch is converted to float), and minimises the L2 loss of an `ImageField`.
The RGB channels are fitted; alpha, where present, is ignored (the paper fits RGB).

Images above `data.stream_pixels` (and .npy / TIFF files of any size with `data.stream` always)
are not held in memory: they are decoded once into the tiled on-disk cache of
`ngpkit.data.tiled_image`, and each step draws `sampler.tiles_per_step` tiles (area-weighted, so
coordinates stay uniform over the image), reads them and draws its coordinates inside them.

Metrics: PSNR = −10 log10(MSE) over pixel centres and RGB channels, with prediction and target
clipped to [0, 1]. 8-bit images are compared in their stored (sRGB-encoded) values / 255; EXR
images on their linear values clipped to [0, 1] (`psnr`); their PNG outputs are tone mapped with
the sRGB curve, and `psnr_display` reports the PSNR of those encoded values as well. Images above
`val_max_pixels` are scored on a fixed random subset of pixel centres, streamed images on
`val_crops` fixed random crops.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
import torch

from ngpkit.data.tiled_image import TiledImage, check_decodable, open_tiled, source_size
from ngpkit.errors import NgpError
from ngpkit.fields.image import ImageField
from ngpkit.imageio_utils import PIL_SUFFIXES, StoredImage, read_image, to_display, write_png
from ngpkit.metrics import mse_to_psnr
from ngpkit.ops.mlp import resolve_precision
from ngpkit.tasks.config import FitOptim, Loop, alias, budget_decay
from ngpkit.tasks.protocol import StepOutput
from ngpkit.tasks.validation import N_MIN_AT_MOST_N_MAX, Relation, at_least, between, fraction


@dataclass
class ImageData:
    """The image to fit."""

    path: str = ""
    """Image file (PNG, JPEG, TIFF, EXR, .npy, ...)."""
    stream: Literal["auto", "always", "never"] = "auto"
    """Decode the image once into a tiled on-disk cache and train tile by tile (memory does not grow
    with the image); auto: images above stream_pixels."""
    stream_pixels: Annotated[int, at_least(1)] = 1 << 27
    """Images with more pixels than this are streamed (stream auto)."""
    tile: Annotated[int, between(8, 4096)] = 256
    """Side of the cache's tiles in pixels (streamed images)."""
    cache_dir: Annotated[str, alias("--cache-dir")] = ""
    """Folder of the tile cache; empty: $NGP_CACHE_DIR or ~/.cache/ngpkit/images."""


@dataclass
class ImageModel:
    """A 2D hash grid and a bias-free ReLU MLP with a linear output."""

    n_levels: Annotated[int, between(1, 64)] = 16
    """Hash-grid levels L."""
    n_features: Annotated[int, between(1, 64)] = 2
    """Features per level F."""
    log2_T: Annotated[int, alias("--log2-T"), between(1, 30)] = 22
    """Hash-table size per level, 2^T entries (14..24)."""
    n_min: Annotated[int, at_least(1)] = 16
    """Coarsest grid resolution."""
    n_max: Annotated[int, at_least(1, also=(0,), meaning="the image's larger side")] = 0
    """Finest grid resolution; 0: the image's larger side (one finest cell per pixel)."""
    hidden: Annotated[int, at_least(1)] = 64
    """Width of the hidden layers."""
    n_hidden: Annotated[int, at_least(0)] = 2
    """Hidden layers."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """MLP matrix products; auto: bf16 where the CPU has AMX, else fp32."""
    relations: ClassVar[tuple[Relation, ...]] = (N_MIN_AT_MOST_N_MAX,)


@dataclass
class ImageSamplerConfig:
    """Training coordinates per step."""

    batch: Annotated[int, at_least(1)] = 1 << 16
    """Coordinates per step, uniform in the image."""
    tiles_per_step: Annotated[int, at_least(1)] = 16
    """Streamed images: tiles each step draws its coordinates from."""


@dataclass
class ImageEval:
    """Validation and the zoomed comparison crop."""

    crop: Annotated[tuple[float, float, float], fraction(each=True, min_len=3)] = (0.4375, 0.4375, 0.125)
    """Zoom crop: left, top, size as fractions of the image."""
    crop_zoom: Annotated[int, at_least(1)] = 4
    """Magnification of the crop comparison."""
    crop_max: Annotated[int, at_least(1)] = 512
    """Largest side of the zoom crop in source pixels (a fraction of a gigapixel image is huge)."""
    val_crops: Annotated[int, at_least(1)] = 16
    """Streamed images: fixed random crops scored at each validation."""
    val_crop_size: Annotated[int, at_least(1)] = 256
    """Side of those crops in pixels."""
    val_max_pixels: Annotated[int, at_least(1)] = 1 << 22
    """Images above this are scored on a fixed random subset of pixel centres."""
    render_chunk: Annotated[int, at_least(1)] = 1 << 18
    """Pixels per field evaluation when rendering."""
    relations: ClassVar[tuple[Relation, ...]] = (
        (("crop",), lambda s: s.crop[2] > 0 and s.crop[0] + s.crop[2] <= 1 and s.crop[1] + s.crop[2] <= 1,
         "crop {crop}: the square (left, top, size) must have a size above 0 and lie inside the image"),
    )


@dataclass
class ImageConfig:
    """Image fitting (Instant-NGP §5.1): uv -> RGB with a 2D hash grid."""

    data: ImageData = field(default_factory=ImageData)
    model: ImageModel = field(default_factory=ImageModel)
    sampler: ImageSamplerConfig = field(default_factory=ImageSamplerConfig)
    optim: FitOptim = field(default_factory=FitOptim)
    eval: ImageEval = field(default_factory=ImageEval)
    loop: Loop = field(default_factory=lambda: Loop(steps=20000, val_every=0, val_minutes=0.25, checkpoint_every=0))


FULL_RECONSTRUCTION_PIXELS = 1 << 26  # larger fits write a preview (ngp image render writes any size)
PREVIEW_SIDE = 4096


def load_image(data: ImageData) -> StoredImage | TiledImage:
    """The image of a fit: in memory, or its tiled cache when it is streamed (see the module docstring)."""
    if not data.path:
        raise NgpError("no image given")
    path = Path(data.path)
    if not path.is_file():
        raise NgpError(f"{path}: image file not found")
    if data.stream_pixels < 1:
        raise NgpError(f"stream_pixels must be positive, got {data.stream_pixels}")
    suffix = path.suffix.lower()
    if data.stream == "always" or (data.stream == "auto" and suffix != ".exr"
                                    and int(np.prod(source_size(path))) > data.stream_pixels):
        if suffix == ".exr":
            raise NgpError(f"{path}: EXR images are read whole; stream a TIFF or .npy instead")
        return open_tiled(path, data.tile, data.cache_dir or None)
    if suffix in PIL_SUFFIXES:
        check_decodable(path)
    return read_image(path)


def make_field(config: ImageConfig, width: int, height: int) -> ImageField:
    """The field an image fit of a width × height image trains (n_max 0: the larger side)."""
    m = config.model
    n_max = m.n_max or max(width, height)
    n_min = min(m.n_min, n_max)
    return ImageField(3, m.n_levels, m.n_features, m.log2_T, n_min, n_max, m.hidden, m.n_hidden,
                      resolve_precision(m.precision))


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


def region_centres(width: int, height: int, left: int, top: int, w: int, h: int) -> torch.Tensor:
    """uv of the pixel centres of the w × h region at (left, top) of a width × height raster, row-major."""
    ys = (torch.arange(top, top + h, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(left, left + w, dtype=torch.float32) + 0.5) / width
    return torch.stack([xs.repeat(h), ys.repeat_interleave(w)], dim=1)


def pixel_centres(width: int, height: int, rows: slice | None = None) -> torch.Tensor:
    """uv of the pixel centres of a width × height raster (optionally only some rows), row-major."""
    r = range(height)[rows] if rows is not None else range(height)
    ys = (torch.arange(r.start, r.stop, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(width, dtype=torch.float32) + 0.5) / width
    return torch.stack([xs.repeat(len(ys)), ys.repeat_interleave(width)], dim=1)


def _srgb(x: torch.Tensor) -> torch.Tensor:
    """The sRGB transfer curve on values in [0, 1] (as ngpkit.imageio_utils.srgb_encode)."""
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def source_info(image: StoredImage | TiledImage) -> dict:
    """What a reopened run needs to know of the image it was fitted to (stored in RUN/frame.json)."""
    dtype = image.dtype if isinstance(image, TiledImage) else image.pixels.dtype
    return {"width": image.width, "height": image.height, "channels": image.channels,
            "dtype": str(dtype), "linear": image.linear, "streamed": isinstance(image, TiledImage)}


def pack_tile(tile: np.ndarray) -> torch.Tensor:
    """(S, S, 4) tensor of an (S, S, 3) tile: RGB and an unused 4th channel (one word per pixel)."""
    out = np.zeros(tile.shape[:2] + (4,), dtype=tile.dtype)
    out[..., :3] = tile
    return torch.from_numpy(out)


class ImageTask:
    """An image fit; `image` may be None for a run reopened to render (`source` then gives the
    size and whether the values are linear)."""

    def __init__(self, config: ImageConfig, image: StoredImage | TiledImage | None,
                 device: str | torch.device = "cpu", source: dict | None = None):
        self.config = config
        self.image = image
        self.source = source_info(image) if image is not None else dict(source or {})
        if not {"width", "height", "linear"} <= set(self.source):
            raise NgpError("image task: need the image or its size and encoding (RUN/frame.json)")
        self.width, self.height = int(self.source["width"]), int(self.source["height"])
        self.linear = bool(self.source["linear"])
        self.device = torch.device(device)
        self.tiled = isinstance(image, TiledImage)
        if self.tiled:
            self.tile_weights = torch.from_numpy(image.tile_areas())
            self.scale = image.scale
        elif image is not None:
            self.pixels = pack_rgb(image).to(self.device)  # compact dtype, (H, W, 4): RGB + unused
            self.scale = image.scale
        self.field = make_field(config, self.width, self.height).to(self.device)

    def _require_image(self) -> StoredImage | TiledImage:
        if self.image is None:
            raise NgpError(f"{self.config.data.path}: this image run was opened without its image")
        return self.image

    # --- Task protocol -------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        return [{"params": list(self.field.encoding.parameters())}, {"params": list(self.field.mlp.parameters())}]

    def lr_factor(self, step: int, progress: float) -> float:
        return budget_decay(progress, self.config.optim.decay_start, self.config.optim.decay_final)

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        self._require_image()
        if self.tiled:
            uv, target = self.tile_batch(self.config.sampler.batch, generator)
        else:
            uv = torch.rand(self.config.sampler.batch, 2, generator=generator).to(self.device)
            target = bilinear_sample(self.pixels, uv, self.scale)[:, :3]
        pred = self.field(uv)
        loss = torch.mean((pred - target) ** 2)
        with torch.no_grad():
            mse = float(torch.mean((pred.clamp(0, 1) - target.clamp(0, 1)) ** 2))
        return StepOutput(loss=loss, log={"psnr": mse_to_psnr(mse)}, rays=uv.shape[0], samples=uv.shape[0])

    def after_step(self, step: int, generator: torch.Generator) -> None:
        return None

    def tile_batch(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """`n` coordinates uniform over a streamed image, drawn inside `tiles_per_step` tiles picked
        with probability proportional to their area, and their bilinear targets (uv, RGB) on the device."""
        image = self.image
        k = max(1, min(self.config.sampler.tiles_per_step, n))
        picks = torch.multinomial(self.tile_weights, k, replacement=True, generator=generator).tolist()
        counts = [n // k + (1 if j < n % k else 0) for j in range(k)]
        side, t = image.tile + 2, image.tile
        uvs, targets = [], []
        for index, count in zip(picks, counts):
            ty, tx = divmod(index, image.tiles_x)
            tw, th = image.tile_extent(ty, tx)
            r = torch.rand(count, 2, generator=generator)
            x, y = tx * t + r[:, 0] * tw, ty * t + r[:, 1] * th  # source pixel coordinates
            local = torch.stack([(x - tx * t + 1) / side, (y - ty * t + 1) / side], dim=1)
            tile = pack_tile(image.read_tile(index)).to(self.device)
            targets.append(bilinear_sample(tile, local.to(self.device), self.scale)[:, :3])
            uvs.append(torch.stack([x / image.width, y / image.height], dim=1))
        return torch.cat(uvs).to(self.device), torch.cat(targets)

    @torch.no_grad()
    def validate(self, step: int, out_dir: Path | None) -> dict[str, float]:
        metrics = self.psnr_metrics()
        if out_dir is not None:
            out_dir = Path(out_dir)
            write_png(out_dir / "crop_comparison.png", self.crop_comparison())
        return metrics

    def finish(self, run_dir: Path) -> dict:
        """After training: RUN/crop_comparison.png and RUN/reconstruction.png at full resolution, or
        for images above FULL_RECONSTRUCTION_PIXELS RUN/reconstruction_preview.png (longer side
        PREVIEW_SIDE; `ngp image render RUN --out FILE.tif` writes the full size, tiled)."""
        if self.width * self.height <= FULL_RECONSTRUCTION_PIXELS:
            write_png(Path(run_dir) / "reconstruction.png", self.render(self.width, self.height))
        else:
            s = PREVIEW_SIDE / max(self.width, self.height)
            write_png(Path(run_dir) / "reconstruction_preview.png",
                      self.render(max(1, round(self.width * s)), max(1, round(self.height * s))))
        write_png(Path(run_dir) / "crop_comparison.png", self.crop_comparison())
        return {}

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])

    # --- evaluation and rendering ------------------------------------------------------------
    def predict(self, uv: torch.Tensor) -> torch.Tensor:
        return predict(self.field, uv, self.config.eval.render_chunk)

    @torch.no_grad()
    def psnr(self) -> float:
        return self.psnr_metrics()["psnr"]

    @torch.no_grad()
    def psnr_metrics(self) -> dict[str, float]:
        """PSNR of the reconstruction at the pixel centres (all of them, or a fixed subset).

        `psnr` compares the stored values clipped to [0, 1] (linear ones for EXR); for linear
        images `psnr_display` also compares their sRGB encodings (what the PNG outputs show).
        """
        self._require_image()
        h, w = self.height, self.width
        linear = self.linear
        sums = {"psnr": 0.0, "psnr_display": 0.0}
        count = 0

        def accumulate(pred: torch.Tensor, target: torch.Tensor) -> None:
            nonlocal count
            sums["psnr"] += float(((pred - target) ** 2).sum(dtype=torch.float64))
            if linear:
                sums["psnr_display"] += float(((_srgb(pred) - _srgb(target)) ** 2).sum(dtype=torch.float64))
            count += target.numel()

        if self.tiled:
            for left, top, size in self.val_crop_boxes():
                pred = self.predict(region_centres(w, h, left, top, size, size)).clamp(0, 1)
                target = torch.from_numpy(self.image.read_region(left, top, size, size).reshape(-1, 3)).float()
                accumulate(pred, (target * self.scale).clamp(0, 1))
        elif h * w <= self.config.eval.val_max_pixels:
            flat = self.pixels.reshape(h * w, 4)[:, :3]
            rows_per_chunk = max(1, self.config.eval.render_chunk // w)
            for r0 in range(0, h, rows_per_chunk):
                rows = slice(r0, min(h, r0 + rows_per_chunk))
                pred = self.predict(pixel_centres(w, h, rows)).clamp(0, 1)
                target = (flat[rows.start * w : rows.stop * w].float().cpu() * self.scale).clamp(0, 1)
                accumulate(pred, target)
        else:
            flat = self.pixels.reshape(h * w, 4)[:, :3]
            g = torch.Generator().manual_seed(1234)
            idx = torch.randint(0, h * w, (self.config.eval.val_max_pixels,), generator=g)
            uv = torch.stack([((idx % w).float() + 0.5) / w, ((idx // w).float() + 0.5) / h], dim=1)
            pred = self.predict(uv).clamp(0, 1)
            target = (flat.index_select(0, idx.to(flat.device)).float().cpu() * self.scale).clamp(0, 1)
            accumulate(pred, target)
        out = {"psnr": mse_to_psnr(sums["psnr"] / count)}
        if linear:
            out["psnr_display"] = mse_to_psnr(sums["psnr_display"] / count)
        return out

    def render(self, width: int, height: int, dtype=np.uint8) -> np.ndarray:
        return render_image(self.field, width, height, self.linear, self.config.eval.render_chunk, dtype)

    def val_crop_boxes(self) -> list[tuple[int, int, int]]:
        """The fixed random crops (left, top, size) a streamed image is scored on."""
        size = max(1, min(self.config.eval.val_crop_size, self.width, self.height))
        g = torch.Generator().manual_seed(1234)
        lefts = torch.randint(0, self.width - size + 1, (self.config.eval.val_crops,), generator=g).tolist()
        tops = torch.randint(0, self.height - size + 1, (self.config.eval.val_crops,), generator=g).tolist()
        return [(x, y, size) for x, y in zip(lefts, tops)]

    def crop_box(self) -> tuple[int, int, int]:
        """The zoom crop in source pixels: left, top, size (clamped into the image and to crop_max)."""
        h, w = self.height, self.width
        fx, fy, fs = self.config.eval.crop
        size = max(1, min(int(round(fs * min(w, h))), w, h, self.config.eval.crop_max))
        left = min(max(0, int(round(fx * w))), w - size)
        top = min(max(0, int(round(fy * h))), h - size)
        return left, top, size

    @torch.no_grad()
    def crop_comparison(self) -> np.ndarray:
        """[reconstruction | original] of the crop, zoomed crop_zoom× (field at the finer pixel
        centres; the original with nearest-neighbour upscaling), as uint8 (S, 2S + gap, 3)."""
        left, top, size = self.crop_box()
        zoom = max(1, self.config.eval.crop_zoom)
        h, w = self.height, self.width
        n = size * zoom
        t = (torch.arange(n, dtype=torch.float32) + 0.5) / zoom
        xs = (left + t) / w
        ys = (top + t) / h
        uv = torch.stack([xs.repeat(n), ys.repeat_interleave(n)], dim=1)
        recon = to_display(self.predict(uv).reshape(n, n, 3).numpy(), self.linear)
        if self.tiled:
            src = self.image.read_region(left, top, size, size).astype(np.float32) * self.scale
        else:
            src = self.pixels[top : top + size, left : left + size, :3].float().cpu().numpy() * self.scale
        orig = to_display(np.repeat(np.repeat(src, zoom, axis=0), zoom, axis=1), self.linear)
        gap = np.full((n, max(2, n // 64), 3), 255, dtype=np.uint8)
        return np.concatenate([recon, gap, orig], axis=1)


@torch.no_grad()
def predict(field: ImageField, uv: torch.Tensor, chunk: int = 1 << 18) -> torch.Tensor:
    """Field values at uv, evaluated in chunks: float32 (N, 3) on the CPU."""
    device = next(field.parameters()).device
    out = [field(part.to(device)).cpu() for part in uv.split(chunk)]
    return torch.cat(out) if out else torch.zeros(0, 3)


@torch.no_grad()
def render_region(field: ImageField, width: int, height: int, left: int, top: int, w: int, h: int, linear: bool,
                  chunk: int = 1 << 18, dtype=np.uint8) -> np.ndarray:
    """The w × h region at (left, top) of a width × height rendering (a crop, or one output tile),
    as `render_image` gives it."""
    values = predict(field, region_centres(width, height, left, top, w, h), chunk).reshape(h, w, 3).numpy()
    return to_display(values, linear) if dtype == np.uint8 else values.astype(dtype)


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
