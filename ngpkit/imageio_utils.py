"""Reading and writing single images for image fitting, in their compact storage type.

8-bit PNG / JPEG / BMP / TIFF / WebP stay uint8 (sRGB-encoded values); 16-bit PNGs and OpenEXR
files (half or float channels, read with the `openexr` package) are stored as float16, so a
large image never gets a float32 copy: only batches are converted to float. EXR values are
linear radiance and are kept as they are (they may exceed 1); `to_display` tone maps them for
PNG output (clip to [0, 1], then the sRGB transfer curve). Unreadable or corrupt files raise
DatasetError naming the file.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ngpkit.errors import DatasetError
from ngpkit.runio import atomic_output, atomic_write_bytes

EXR_SUFFIXES = (".exr",)
PIL_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass
class StoredImage:
    """pixels (H, W, C) uint8 or float16, C in {1, 2, 3, 4} (grey, grey+alpha, RGB, RGBA)."""

    pixels: np.ndarray
    path: Path
    linear: bool  # True: linear radiance (EXR); False: display-encoded values (8/16-bit formats)

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def channels(self) -> int:
        return int(self.pixels.shape[2])

    @property
    def has_alpha(self) -> bool:
        return self.channels in (2, 4)

    @property
    def scale(self) -> float:
        """Factor that maps stored values to floats (1/255 for uint8)."""
        return 1.0 / 255.0 if self.pixels.dtype == np.uint8 else 1.0

    def rgb(self) -> np.ndarray:
        """(H, W, 3) view or copy of the colour channels in the storage dtype (grey is repeated)."""
        if self.channels >= 3:
            return self.pixels[..., :3]
        return np.repeat(self.pixels[..., :1], 3, axis=2)


def read_image(path: str | Path) -> StoredImage:
    """Read PNG / JPEG / ... (PIL) or OpenEXR into compact storage; DatasetError on any failure."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    suffix = path.suffix.lower()
    if suffix in EXR_SUFFIXES:
        return StoredImage(_read_exr(path), path, linear=True)
    if suffix in PIL_SUFFIXES:
        return StoredImage(_read_pil(path), path, linear=False)
    if suffix == ".npy":
        return StoredImage(_read_npy(path), path, linear=False)
    raise DatasetError(f"{path}: unsupported image format '{path.suffix}' (use .exr, .npy or {', '.join(PIL_SUFFIXES)})")


def _read_npy(path: Path) -> np.ndarray:
    """An H x W[ x C] .npy array: uint8 as it is, uint16 / float as float16 values in [0, 1]."""
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable .npy array ({exc})") from None
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4) or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DatasetError(f"{path}: need an H x W or H x W x 1..4 array, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if arr.dtype == np.uint16:
        return (arr.astype(np.float32) / 65535.0).astype(np.float16)
    if arr.dtype in (np.float16, np.float32, np.float64):
        if not np.isfinite(arr).all():
            raise DatasetError(f"{path}: the array holds non-finite values")
        return arr.astype(np.float16)
    raise DatasetError(f"{path}: unsupported pixel type {arr.dtype} (use uint8, uint16, float16 or float32)")


def _read_pil(path: Path) -> np.ndarray:
    from PIL import Image

    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # gigapixel inputs are the point here, not a decompression bomb
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                arr = np.asarray(im)
                peak = 65535.0 if mode.startswith("I;16") or arr.max() > 255 else 255.0
                out = (arr.astype(np.float32) / peak).astype(np.float16)[..., None]
                return out
            if mode == "F":
                return np.asarray(im, dtype=np.float32).astype(np.float16)[..., None]
            if mode not in ("L", "LA", "RGB", "RGBA"):
                im = im.convert("RGBA" if ("A" in mode or "transparency" in im.info) else "RGB")
            arr = np.asarray(im, dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as exc:
        raise DatasetError(f"{path}: unreadable image ({type(exc).__name__}: {exc})") from exc
    finally:
        Image.MAX_IMAGE_PIXELS = limit
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DatasetError(f"{path}: empty image")
    return np.ascontiguousarray(arr)


_EXR_ORDER = (("R", "G", "B", "A"), ("R", "G", "B"), ("Y", "A"), ("Y",))


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = f.channels()
            names = set(channels)
            order = next((o for o in _EXR_ORDER if set(o) <= names), None)
            if order is None:
                raise DatasetError(f"{path}: EXR channels {sorted(names)} hold no R,G,B or Y layer")
            h, w = channels[order[0]].pixels.shape[:2]
            out = np.empty((h, w, len(order)), dtype=np.float16)
            for k, name in enumerate(order):
                px = channels[name].pixels
                if px.shape[:2] != (h, w):
                    raise DatasetError(f"{path}: EXR channel '{name}' is subsampled ({px.shape} vs {(h, w)})")
                out[..., k] = px  # converts half / float / uint channel by channel
    except DatasetError:
        raise
    except Exception as exc:  # the binding raises RuntimeError / OSError for corrupt files
        raise DatasetError(f"{path}: unreadable EXR ({type(exc).__name__}: {exc})") from exc
    if h == 0 or w == 0:
        raise DatasetError(f"{path}: empty image")
    if not np.isfinite(out).all():
        raise DatasetError(f"{path}: EXR holds non-finite values (inf/NaN, or beyond the half-float range)")
    return out


# --- output ------------------------------------------------------------------------------


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve (IEC 61966-2-1) on values in [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def to_display(rgb: np.ndarray, linear: bool) -> np.ndarray:
    """uint8 image for PNG output: clip to [0, 1], sRGB-encode linear data, round."""
    x = srgb_encode(rgb) if linear else np.clip(rgb, 0.0, 1.0)
    return (x * 255.0 + 0.5).astype(np.uint8)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a uint8 (H, W), (H, W, 3) or (H, W, 4) array as PNG, atomically."""
    from PIL import Image

    path = Path(path)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_exr(path: str | Path, rgb: np.ndarray, half: bool = True) -> Path:
    """Write an (H, W, 3|4) float array as an OpenEXR file (half or float channels), atomically."""
    import OpenEXR

    path = Path(path)
    names = "RGBA"[: rgb.shape[2]]
    dtype = np.float16 if half else np.float32
    channels = {n: np.ascontiguousarray(rgb[..., k].astype(dtype)) for k, n in enumerate(names)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_output(path, suffix=".exr") as tmp, OpenEXR.File(header, channels) as f:
        f.write(str(tmp))
    return path


TIFF_MAX_SIDE = (1 << 32) - 1  # TIFF stores the image size as 32-bit numbers
TIFF_TILE_INDEX_BYTES = 48  # per tile, held until the file is closed: its offset and byte count, as
# tifffile's Python lists and as the packed tag values
DEFLATE_MAX_RATIO = 1032  # zlib never compresses better than this: the least a tiled TIFF takes on disk


def check_tiled_tiff(path: Path, width: int, height: int, dtype, tile: int = 256,
                     available: int | None = None, free_disk: int | None = None) -> None:
    """Refuse, before any tile is rendered, a tiled TIFF that cannot be written: a side beyond
    TIFF's 32-bit sizes, a tile index beyond the memory available, or more disk than is free
    even at deflate's best compression (`available`, `free_disk`: default what there is now)."""
    import shutil

    from ngpkit.memory import Need, check_needs, format_bytes

    if width > TIFF_MAX_SIDE or height > TIFF_MAX_SIDE:
        raise DatasetError(f"{path}: {width}x{height} exceeds TIFF's largest image ({TIFF_MAX_SIDE} pixels a side)")
    tiles = -(-width // tile) * -(-height // tile)
    check_needs([Need("TIFF tile index", float(tiles) * TIFF_TILE_INDEX_BYTES,
                      f"{width}x{height} in {tiles:,} tiles of {tile}x{tile}")], f"{path}", "cpu", available,
                "lower --scale, or render a --crop")
    least = float(width) * height * 3 * np.dtype(dtype).itemsize / DEFLATE_MAX_RATIO
    if free_disk is None:
        folder = Path(path).absolute().parent
        while not folder.exists():  # the folders that the write will create
            folder = folder.parent
        free_disk = shutil.disk_usage(folder).free
    if least > free_disk:
        raise DatasetError(f"{path}: a {width}x{height} TIFF takes at least {format_bytes(least)} on disk even at "
                           f"deflate's best compression, and {format_bytes(free_disk)} is free; lower --scale, "
                           "or render a --crop")


def write_tiled_tiff(path: str | Path, width: int, height: int, dtype, tile_fn, tile: int = 256) -> Path:
    """Write a width × height RGB TIFF tile by tile (tiled, deflate-compressed), atomically:
    `tile_fn(left, top, w, h)` gives each (h, w, 3) tile, so the image is never whole in memory.
    Sizes that cannot be written are refused first (`check_tiled_tiff`)."""
    import tifffile

    path = Path(path)
    check_tiled_tiff(path, width, height, dtype, tile)

    def tiles():
        for top in range(0, height, tile):
            for left in range(0, width, tile):
                w, h = min(tile, width - left), min(tile, height - top)
                block = np.zeros((tile, tile, 3), dtype=dtype)
                block[:h, :w] = tile_fn(left, top, w, h)
                yield block

    with atomic_output(path, suffix=path.suffix) as tmp:
        tifffile.imwrite(tmp, tiles(), shape=(height, width, 3), dtype=dtype, tile=(tile, tile),
                         photometric="rgb", compression="zlib", bigtiff=height * width * 3 * np.dtype(dtype).itemsize > 2**31)
    return path


def write_image(path: str | Path, rgb: np.ndarray, linear: bool) -> Path:
    """Write RGB by suffix: .exr keeps float values; .png/.jpg take uint8 as is or tone map floats."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in EXR_SUFFIXES:
        return write_exr(path, rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb)
    display = rgb if rgb.dtype == np.uint8 else to_display(rgb, linear)
    if suffix == ".png":
        return write_png(path, display)
    if suffix in (".jpg", ".jpeg"):
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(display)).save(buf, format="JPEG", quality=95)
        atomic_write_bytes(path, buf.getvalue())
        return path
    raise DatasetError(f"{path}: unsupported output format '{path.suffix}' (use .png, .jpg or .exr)")
