"""One image larger than memory, for image fitting: decoded once into a tiled on-disk cache.

The cache (`tiles.bin` + `index.json`, in a folder named by a hash of the file and the tile size)
holds the image's RGB channels, uint8 or float16 as the source stores them, tile by tile: tile
(ty, tx) covers source pixels [ty T, ty T + T) x [tx T, tx T + T) and is stored with a one-pixel
border on every side (T + 2 square, edge pixels repeated outside the image), so a bilinear lookup
anywhere inside a tile needs that tile alone. A tile is one `pread`: nothing is memory-mapped, so
the process's resident memory does not grow with the image.

Sources, read band by band (T + 2 rows at a time):
- `.npy` (uint8, uint16, float16 or float32; H x W or H x W x C, C-order): read in place;
- TIFF (tifffile): uncompressed contiguous pages are read in place; tiled or compressed ones are
  decoded segment by segment into a raw file first;
- anything PIL reads (PNG, JPEG, ...): decoded whole in memory (PNG cannot be read in parts);
  refused up front with the estimate when that would not fit in the memory available.
Values: uint8 stays uint8 (display-encoded /255); 16-bit and float sources become float16 in [0, 1].
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ngpkit.data.image_store import default_cache_dir, publish_folder
from ngpkit.errors import DatasetError
from ngpkit.runio import temp_sibling

TILES, INDEX = "tiles.bin", "index.json"
TILED_VERSION = 1
TIFF_SUFFIXES = (".tif", ".tiff")


def available_memory() -> int:
    """Bytes of memory available to a new allocation (MemAvailable), or physical memory."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


@dataclass
class Source:
    """An image file read band by band: rows(r0, r1) -> (r1 - r0, W, 3) in the storage dtype."""

    path: Path
    width: int
    height: int
    channels: int  # of the file (1 grey, 2 grey + alpha, 3 RGB, 4 RGBA)
    dtype: np.dtype  # storage: uint8 or float16
    rows: Callable[[int, int], np.ndarray]
    cleanup: Callable[[], None] = lambda: None


def _to_storage(band: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """RGB in the storage dtype from a (rows, W[, C]) band of any supported dtype."""
    if band.ndim == 2:
        band = band[..., None]
    if band.shape[2] in (1, 2):
        band = np.repeat(band[..., :1], 3, axis=2)
    band = band[..., :3]
    if band.dtype == dtype:
        return np.ascontiguousarray(band)
    if band.dtype == np.uint16:
        return (band.astype(np.float32) / 65535.0).astype(np.float16)
    return np.clip(band.astype(np.float32), 0.0, 1.0).astype(np.float16)


def _storage_dtype(dtype: np.dtype, path: Path) -> np.dtype:
    if dtype == np.uint8:
        return np.dtype(np.uint8)
    if dtype in (np.uint16, np.float16, np.float32):
        return np.dtype(np.float16)
    raise DatasetError(f"{path}: unsupported pixel type {dtype} (use uint8, uint16, float16 or float32)")


def _raw_source(path: Path, fd: int, offset: int, shape: tuple[int, ...], dtype: np.dtype,
                cleanup: Callable[[], None]) -> Source:
    """A row-major (H, W[, C]) array at `offset` of an open file, read with pread."""
    h, w = int(shape[0]), int(shape[1])
    c = int(shape[2]) if len(shape) == 3 else 1
    if h < 1 or w < 1 or c not in (1, 2, 3, 4):
        raise DatasetError(f"{path}: unsupported image shape {tuple(shape)} (H x W or H x W x 1..4)")
    store = _storage_dtype(np.dtype(dtype), path)
    row_bytes = w * c * np.dtype(dtype).itemsize

    def rows(r0: int, r1: int) -> np.ndarray:
        data = os.pread(fd, (r1 - r0) * row_bytes, offset + r0 * row_bytes)
        if len(data) != (r1 - r0) * row_bytes:
            raise DatasetError(f"{path}: file is truncated (rows {r0}..{r1} of {h})")
        return _to_storage(np.frombuffer(data, dtype=dtype).reshape(r1 - r0, w, c), store)

    return Source(path, w, h, c, store, rows, cleanup)


def _npy_header(f) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of an open .npy file, leaving it at the data."""
    major, _ = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
    return read(f)


def _npy_source(path: Path) -> Source:
    try:
        with open(path, "rb") as f:
            shape, fortran, dtype = _npy_header(f)
            offset = f.tell()
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable .npy array ({exc})") from None
    fd = os.open(path, os.O_RDONLY)
    if fortran or len(shape) not in (2, 3):
        os.close(fd)
        raise DatasetError(f"{path}: need a C-order H x W or H x W x C array, got shape {shape}"
                           f"{' (Fortran order)' if fortran else ''}")
    return _raw_source(path, fd, offset, shape, dtype, lambda: os.close(fd))


def _tiff_source(path: Path, scratch: Path) -> Source:
    import tifffile

    try:
        tif = tifffile.TiffFile(path)
        page = tif.pages[0]
        shape, dtype = tuple(page.shape), np.dtype(page.dtype)
        if page.planarconfig == 2 and len(shape) == 3:
            raise DatasetError(f"{path}: planar (separate-plane) TIFFs are not supported; save it interleaved")
        contiguous = page.compression == 1 and bool(page.is_contiguous) and not page.is_tiled
        offset = int(page.dataoffsets[0]) if contiguous else 0
    except (OSError, ValueError, tifffile.TiffFileError) as exc:
        raise DatasetError(f"{path}: unreadable TIFF ({exc})") from None
    if contiguous:  # uncompressed, one run of bytes: read in place
        tif.close()
        fd = os.open(path, os.O_RDONLY)
        return _raw_source(path, fd, offset, shape, dtype, lambda: os.close(fd))
    # Tiled or compressed: decode segment by segment into a raw row-major file (never all in memory).
    raw = scratch / "decoded.raw"
    h, w = shape[0], shape[1]
    c = shape[2] if len(shape) == 3 else 1
    px = c * dtype.itemsize
    fd = os.open(raw, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.ftruncate(fd, h * w * px)
        for segment, index, _ in page.segments():
            _, _, y, x, _ = index
            seg = np.asarray(segment).reshape(segment.shape[1], segment.shape[2], -1)
            rows_here, cols_here = min(seg.shape[0], h - y), min(seg.shape[1], w - x)
            for r in range(rows_here):
                os.pwrite(fd, np.ascontiguousarray(seg[r, :cols_here]).tobytes(), ((y + r) * w + x) * px)
    except (OSError, ValueError, RuntimeError) as exc:
        os.close(fd)
        raise DatasetError(f"{path}: cannot decode TIFF ({type(exc).__name__}: {exc})") from None
    finally:
        tif.close()

    def cleanup() -> None:
        os.close(fd)
        raw.unlink(missing_ok=True)

    return _raw_source(path, fd, 0, shape, dtype, cleanup)


def pil_decoded_bytes(path: Path) -> tuple[int, int, int]:
    """(width, height, bytes PIL and the copy to numpy need at the peak) from the header."""
    from PIL import Image

    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # a gigapixel image is the point here; restored after, for every other reader
    try:
        with Image.open(path) as im:
            w, h = im.width, im.height
            per_px = {"1": 1, "L": 1, "P": 1, "LA": 2, "RGB": 3, "RGBA": 4, "I;16": 2, "I": 4, "F": 4}.get(im.mode, 4)
    except (OSError, ValueError, SyntaxError) as exc:
        raise DatasetError(f"{path}: unreadable image ({type(exc).__name__}: {exc})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = limit
    return w, h, 2 * w * h * per_px


def check_decodable(path: Path) -> None:
    """Refuse, with the estimate, a PNG / JPEG / ... that would not fit in memory to decode."""
    w, h, need = pil_decoded_bytes(path)
    have = available_memory()
    if need > 0.8 * have:
        raise DatasetError(f"{path}: decoding this {w}x{h} {path.suffix.lstrip('.').upper()} needs about "
                           f"{need / 2**30:.1f} GiB of memory and {have / 2**30:.1f} GiB are available "
                           f"(formats that cannot be read in parts are decoded whole): convert it to a TIFF or "
                           f".npy, which are read band by band")


def _pil_source(path: Path) -> Source:
    from ngpkit.imageio_utils import read_image

    check_decodable(path)
    pixels = read_image(path).pixels
    store = _storage_dtype(pixels.dtype, path)
    h, w = pixels.shape[:2]
    return Source(path, w, h, pixels.shape[2], store, lambda r0, r1: _to_storage(pixels[r0:r1], store))


def open_source(path: Path, scratch: Path) -> Source:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _npy_source(path)
    if suffix in TIFF_SUFFIXES:
        return _tiff_source(path, scratch)
    return _pil_source(path)


def source_size(path: Path) -> tuple[int, int]:
    """(width, height) from the header of a .npy, TIFF or PIL-readable file, without its pixels."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            with open(path, "rb") as f:
                shape, _, _ = _npy_header(f)
            return int(shape[1]), int(shape[0])
        if suffix in TIFF_SUFFIXES:
            import tifffile

            with tifffile.TiffFile(path) as tif:
                shape = tif.pages[0].shape
            return int(shape[1]), int(shape[0])
    except (OSError, ValueError, IndexError) as exc:
        raise DatasetError(f"{path}: unreadable image header ({exc})") from None
    w, h, _ = pil_decoded_bytes(path)
    return w, h


class TiledImage:
    """The tiled cache of one image (see the module docstring)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        try:
            index = json.loads((self.folder / INDEX).read_text())
            self.width, self.height, self.tile = int(index["width"]), int(index["height"]), int(index["tile"])
            self.dtype = np.dtype(index["dtype"])
            self.source_channels = int(index["channels"])
            self.path = Path(index["source"])
        except (OSError, ValueError, KeyError) as exc:
            raise DatasetError(f"{self.folder / INDEX}: unreadable tile-cache index ({exc}); delete {self.folder}") from None
        self.tiles_x = -(-self.width // self.tile)
        self.tiles_y = -(-self.height // self.tile)
        side = self.tile + 2
        self.tile_bytes = side * side * 3 * self.dtype.itemsize
        expected = self.tiles_x * self.tiles_y * self.tile_bytes
        if (self.folder / TILES).stat().st_size != expected:
            raise DatasetError(f"{self.folder / TILES}: tile cache is incomplete; delete {self.folder}")
        self._fd = os.open(self.folder / TILES, os.O_RDONLY)

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None

    @property
    def linear(self) -> bool:
        return False

    @property
    def channels(self) -> int:
        return self.source_channels

    @property
    def scale(self) -> float:
        """Factor that maps stored values to floats (1/255 for uint8)."""
        return 1.0 / 255.0 if self.dtype == np.uint8 else 1.0

    def tile_extent(self, ty: int, tx: int) -> tuple[int, int]:
        """(width, height) of the source pixels tile (ty, tx) covers."""
        return min(self.tile, self.width - tx * self.tile), min(self.tile, self.height - ty * self.tile)

    def tile_areas(self) -> np.ndarray:
        """(tiles_y * tiles_x,) source pixels per tile, row-major (for area-weighted tile draws)."""
        w = np.minimum(self.tile, self.width - np.arange(self.tiles_x) * self.tile)
        h = np.minimum(self.tile, self.height - np.arange(self.tiles_y) * self.tile)
        return (h[:, None] * w[None, :]).reshape(-1).astype(np.float64)

    def read_tile(self, index: int) -> np.ndarray:
        """Tile `index` (ty * tiles_x + tx) with its border: (T + 2, T + 2, 3) in the storage dtype."""
        data = os.pread(self._fd, self.tile_bytes, index * self.tile_bytes)
        side = self.tile + 2
        return np.frombuffer(data, dtype=self.dtype).reshape(side, side, 3)

    def read_region(self, left: int, top: int, width: int, height: int) -> np.ndarray:
        """Source pixels [top, top + height) x [left, left + width) as (height, width, 3)."""
        if not (0 <= left and 0 <= top and width > 0 and height > 0 and left + width <= self.width
                and top + height <= self.height):
            raise DatasetError(f"{self.path}: region {width}x{height} at ({left}, {top}) is outside the "
                               f"{self.width}x{self.height} image")
        out = np.empty((height, width, 3), dtype=self.dtype)
        t = self.tile
        for ty in range(top // t, (top + height - 1) // t + 1):
            for tx in range(left // t, (left + width - 1) // t + 1):
                tile = self.read_tile(ty * self.tiles_x + tx)
                y0, y1 = max(top, ty * t), min(top + height, ty * t + t)
                x0, x1 = max(left, tx * t), min(left + width, tx * t + t)
                out[y0 - top : y1 - top, x0 - left : x1 - left] = tile[y0 - ty * t + 1 : y1 - ty * t + 1,
                                                                      x0 - tx * t + 1 : x1 - tx * t + 1]
        return out


def tiled_key(path: Path, tile: int) -> str:
    st = os.stat(path)
    text = f"ngpkit-tiles-v{TILED_VERSION} tile={tile}\n{Path(path).resolve()}\t{st.st_size}\t{st.st_mtime_ns}\n"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def open_tiled(path: str | Path, tile: int = 256, cache_dir: str | Path | None = None) -> TiledImage:
    """The tiled cache of image `path` (built now, band by band, unless it exists) in `cache_dir`
    (default: $NGP_CACHE_DIR or ~/.cache/ngpkit/images)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    if tile < 8:
        raise DatasetError(f"tile size must be at least 8, got {tile}")
    root = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    folder = root / f"tiles-{tiled_key(path, tile)}"
    if (folder / INDEX).is_file():
        return TiledImage(folder)
    root.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(folder, directory=True)
    try:
        source = open_source(path, tmp)
        try:
            _write_tiles(source, tile, tmp)
        finally:
            source.cleanup()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish_folder(tmp, folder, INDEX)
    return TiledImage(folder)


def _write_tiles(source: Source, tile: int, folder: Path) -> None:
    w, h = source.width, source.height
    tiles_x, tiles_y = -(-w // tile), -(-h // tile)
    need = tiles_x * tiles_y * (tile + 2) ** 2 * 3 * source.dtype.itemsize
    free = shutil.disk_usage(folder).free
    if need > free:
        raise DatasetError(f"{folder.parent}: not enough disk for the tile cache of {source.path}: about "
                           f"{need / 2**30:.2f} GiB needed, {free / 2**30:.2f} GiB free (choose another --cache-dir)")
    cols = np.clip(np.arange(-1, tiles_x * tile + 1), 0, w - 1)  # source column of every padded column
    with open(folder / TILES, "wb") as f:
        for ty in range(tiles_y):
            r0, r1 = max(0, ty * tile - 1), min(h, ty * tile + tile + 1)
            band = source.rows(r0, r1)
            rows = np.clip(np.arange(ty * tile - 1, ty * tile + tile + 1), 0, h - 1) - r0
            band = band[rows][:, cols]  # (T + 2, tiles_x T + 2, 3), edges repeated
            for tx in range(tiles_x):
                f.write(np.ascontiguousarray(band[:, tx * tile : tx * tile + tile + 2]).tobytes())
        f.flush()
        os.fsync(f.fileno())
    index = {"version": TILED_VERSION, "source": str(source.path.resolve()), "width": w, "height": h,
             "channels": source.channels, "dtype": source.dtype.name, "tile": tile}
    (folder / INDEX).write_text(json.dumps(index))
