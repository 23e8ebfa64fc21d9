"""Decoded images on disk: a uint8 cache that a Scene holds in place of a list of arrays.

A capture of a thousand 1080p frames is 6 GB of pixels; decoding it into RAM (and stacking a
training copy) does not scale. With the cache, every image is decoded once into one flat uint8
file (`pixels.u8`, images back to back, each (H, W, C) row-major) beside an `index.json` of
shapes and offsets, in a folder named by a hash of the image files (path, size, mtime) and the
downscale factor, so later runs, `ngp eval` and resumed runs reuse it without decoding. The index
holds each image's CRC32, checked whenever a cache is reopened (one sequential read of the file,
about 0.3 s per GB from the page cache), and every field of the index is validated, so zeroed or
damaged pixels and a damaged index are one DatasetError naming the file, never a silent
training on wrong pixels.

`CachedImages` is a read-only sequence of (H, W, C) uint8 arrays, so a Scene holds it exactly
where it holds a list: `images[i]` is a memory-mapped view of one image (mapped while it is
used, unmapped when it is dropped), `img.shape` costs nothing. Training batches do not map the
file: `gather` reads each pixel with `pread`, so the process's resident memory does not grow
with the capture (a mapping would: the page cache maps large folios, several MB per touched
pixel, which count towards RSS). The pixels come from the page cache when it holds the file
and from the disk otherwise.

How images are held is chosen around the loading (`image_storage`), not by the format readers:
`load_images` asks `storage_for(paths, factor)`. By default images stay in memory unless they
exceed `AUTO_CACHE_BYTES` decoded; `cache_dir` forces the cache (in that folder), `in_memory`
forbids it.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import os
import shutil
import zlib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ngpkit.errors import DatasetError
from ngpkit.runio import temp_sibling

CACHE_VERSION = 2  # bump when the decoding or the index changes (the key then changes, old caches are unused)
MAX_CHANNELS = 4
CHECK_CHUNK = 16 << 20  # bytes read at a time when checking the CRCs
PIXELS, INDEX = "pixels.u8", "index.json"
AUTO_CACHE_BYTES = 2 << 30  # default: cache the images when they exceed 2 GiB decoded


def default_cache_dir() -> Path:
    """$NGP_CACHE_DIR, else $XDG_CACHE_HOME/ngpkit/images, else ~/.cache/ngpkit/images."""
    if os.environ.get("NGP_CACHE_DIR"):
        return Path(os.environ["NGP_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "ngpkit" / "images"


@dataclass(frozen=True)
class ImageStorage:
    """How `load_images` holds decoded images: "auto" (by size), "memory" or "cache"."""

    mode: str = "auto"
    cache_dir: Path | None = None  # None: default_cache_dir()

    def folder(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir is not None else default_cache_dir()


_STORAGE: contextvars.ContextVar[ImageStorage | None] = contextvars.ContextVar("ngp_image_storage", default=None)


@contextlib.contextmanager
def image_storage(cache_dir: str | Path | None = None, in_memory: bool = False) -> Iterator[ImageStorage]:
    """Within this block, datasets are loaded into the cache in `cache_dir` (when given), into RAM
    (`in_memory`), or by size (neither). Both at once is an error."""
    if cache_dir and in_memory:
        raise DatasetError("--cache-dir and --in-memory exclude each other: choose where the decoded images go")
    storage = ImageStorage("cache", Path(cache_dir).expanduser()) if cache_dir else \
        ImageStorage("memory") if in_memory else ImageStorage()
    token = _STORAGE.set(storage)
    try:
        yield storage
    finally:
        _STORAGE.reset(token)


def current_storage() -> ImageStorage:
    """The storage that the innermost `image_storage` block chose (default: by size)."""
    return _STORAGE.get() or ImageStorage()


def estimate_bytes(paths: Sequence[Path], factor: int) -> int:
    """Decoded uint8 size of the images from their headers (4 channels where the file has alpha,
    else 3); files PIL cannot open without decoding (EXR) count their size on disk."""
    from PIL import Image

    total = 0
    for p in paths:
        try:
            with Image.open(p) as im:
                channels = 4 if ("A" in im.getbands() or "transparency" in im.info) else 3
                total += (im.width // factor) * (im.height // factor) * channels
        except (OSError, ValueError, Image.DecompressionBombError):  # read_image says what is wrong with it
            total += os.path.getsize(p)
    return total


def storage_for(paths: Sequence[Path], factor: int) -> str:
    """"memory" or "cache": what the current `image_storage` says for these images."""
    storage = current_storage()
    if storage.mode != "auto":
        return storage.mode
    return "cache" if estimate_bytes(paths, factor) > AUTO_CACHE_BYTES else "memory"


def cache_key(paths: Sequence[Path], factor: int) -> str:
    """A hash of the files (absolute path, size, modification time) and the downscale factor."""
    h = hashlib.sha256(f"ngpkit-images-v{CACHE_VERSION} downscale={factor}\n".encode())
    for p in paths:
        st = os.stat(p)
        h.update(f"{Path(p).resolve()}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:24]


def _rebuild_hint(folder: Path) -> str:
    return f"delete {folder} (it is rebuilt from the images on the next run)"


def _whole_numbers(index: dict, key: str, n: int | None, width: int, low: int, high: int, where: Path) -> list:
    """index[key]: a list (of `n` items when given) of `width` whole numbers in [low, high] each
    (width 0: plain numbers, not lists); DatasetError naming the field otherwise."""
    values = index.get(key)
    if not isinstance(values, list) or (n is not None and len(values) != n):
        raise DatasetError(f"{where}: '{key}' must be a list{'' if n is None else f' of {n} entries'}; "
                           f"{_rebuild_hint(where.parent)}")
    for i, value in enumerate(values):
        items = [value] if width == 0 else value if isinstance(value, list) and len(value) == width else None
        if items is None or not all(type(v) is int and low <= v <= high for v in items):
            raise DatasetError(f"{where}: '{key}'[{i}] is {str(value)[:60]}, not {'a' if width == 0 else width} whole "
                               f"number{'' if width == 0 else 's'} in [{low}, {high}]; {_rebuild_hint(where.parent)}")
    return values


def read_index(folder: Path) -> dict:
    """The cache's index.json with every field checked: its version, each image's (H, W, C) shape,
    offset (the images lie back to back), original (width, height) and CRC32."""
    where = Path(folder) / INDEX
    try:
        index = json.loads(where.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{where}: unreadable image-cache index ({exc}); {_rebuild_hint(folder)}") from None
    if not isinstance(index, dict) or index.get("version") != CACHE_VERSION:
        version = index.get("version") if isinstance(index, dict) else None
        raise DatasetError(f"{where}: not an image-cache index of version {CACHE_VERSION} (version {version!r}); "
                           f"{_rebuild_hint(folder)}")
    shapes = _whole_numbers(index, "shapes", None, 3, 1, 1 << 31, where)
    bad = next((i for i, s in enumerate(shapes) if s[2] > MAX_CHANNELS), None)
    if bad is not None:
        raise DatasetError(f"{where}: 'shapes'[{bad}] has {shapes[bad][2]} channels (at most {MAX_CHANNELS}); "
                           f"{_rebuild_hint(folder)}")
    n = len(shapes)
    offsets = _whole_numbers(index, "offsets", n, 0, 0, 1 << 62, where)
    _whole_numbers(index, "sizes", n, 2, 1, 1 << 31, where)
    _whole_numbers(index, "crc32", n, 0, 0, (1 << 32) - 1, where)
    expected = 0
    for i, (offset, (h, w, c)) in enumerate(zip(offsets, shapes)):
        if offset != expected:
            raise DatasetError(f"{where}: 'offsets'[{i}] is {offset}, but image {i} starts at byte {expected} (the "
                               f"images lie back to back); {_rebuild_hint(folder)}")
        expected += h * w * c
    return index


class CachedImages(Sequence):
    """The images of a cache folder as a read-only sequence of (H, W, C) uint8 arrays; opening it
    validates the index and (unless `verify` is False: a cache just written) every image's CRC32."""

    def __init__(self, folder: Path, verify: bool = True):
        self.folder = Path(folder)
        index = read_index(self.folder)
        self.shapes = np.asarray(index["shapes"], dtype=np.int64).reshape(-1, 3)  # (N, 3): H, W, C
        self.offsets = np.asarray(index["offsets"], dtype=np.int64)
        self.sizes = [tuple(s) for s in index["sizes"]]  # each file's original (width, height)
        self.path = self.folder / PIXELS
        nbytes = int((self.shapes.prod(axis=1)).sum())
        if not self.path.is_file() or self.path.stat().st_size != nbytes:
            raise DatasetError(f"{self.path}: image cache is incomplete (expected {nbytes} bytes); "
                               f"{_rebuild_hint(self.folder)}")
        self._fd = os.open(self.path, os.O_RDONLY)
        if verify:
            self.verify(index["crc32"], index.get("files"))

    def verify(self, crcs: list[int], files: list | None = None) -> None:
        """DatasetError naming the cache file and the first image whose bytes fail their CRC32."""
        buffer = bytearray(CHECK_CHUNK)
        for i, (offset, expected) in enumerate(zip(self.offsets.tolist(), crcs)):
            crc, done, size = 0, 0, int(self.shapes[i].prod())
            while done < size:
                n = os.preadv(self._fd, [memoryview(buffer)[: min(CHECK_CHUNK, size - done)]], offset + done)
                if n <= 0:
                    raise DatasetError(f"{self.path}: image cache is truncated; {_rebuild_hint(self.folder)}")
                crc = zlib.crc32(memoryview(buffer)[:n], crc)
                done += n
            if crc != expected:
                source = f" (from {files[i]})" if isinstance(files, list) and i < len(files) else ""
                raise DatasetError(f"{self.path}: image cache is damaged: image {i}{source} fails its CRC32 check "
                                   f"(the file changed after it was written); {_rebuild_hint(self.folder)}")

    def close(self) -> None:
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.offsets)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        i = int(index)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"image {index} of {len(self)}")
        h, w, c = (int(v) for v in self.shapes[i])
        return np.memmap(self.path, dtype=np.uint8, mode="r", offset=int(self.offsets[i]), shape=(h, w, c))

    def __setitem__(self, index, value) -> None:
        raise TypeError(f"{self.folder}: cached images are read-only (load with --in-memory to edit them)")

    @property
    def nbytes(self) -> int:
        return int(self.shapes.prod(axis=1).sum())

    def gather(self, image: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Pixels (row, col) of images `image` (equal-length int arrays) as (n, 4) uint8 RGBA
        (alpha 255 for RGB images), read with pread: nothing is mapped into memory."""
        image = np.asarray(image, dtype=np.int64)
        shapes = self.shapes[image]
        channels = shapes[:, 2]
        offs = self.offsets[image] + (np.asarray(row, np.int64) * shapes[:, 1] + np.asarray(col, np.int64)) * channels
        out = np.full((len(image), 4), 255, dtype=np.uint8)
        fd, pread = self._fd, os.pread
        for c in np.unique(channels):
            sel = np.flatnonzero(channels == c)
            data = b"".join([pread(fd, int(c), o) for o in offs[sel].tolist()])
            if len(data) != len(sel) * int(c):
                raise DatasetError(f"{self.path}: image cache is truncated; delete {self.folder}")
            out[sel, : int(c)] = np.frombuffer(data, dtype=np.uint8).reshape(len(sel), int(c))
        return out


def build_cache(paths: Sequence[Path], factor: int, decode: Callable[[Path, int], tuple[np.ndarray, tuple[int, int]]],
                cache_dir: Path, workers: int = 2) -> CachedImages:
    """The cache of `paths` at `factor` in `cache_dir` (decoded now unless it exists): `decode(path,
    factor)` gives one (H, W, C) uint8 image and the file's size. At most 2 x workers decoded
    images are held at once; the folder appears only when complete (written aside and renamed),
    so concurrent loaders never see half a cache."""
    folder = Path(cache_dir) / f"{cache_key(paths, factor)}"
    if (folder / INDEX).is_file():
        return CachedImages(folder)
    estimate = estimate_bytes(paths, factor)
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(cache_dir).free
    if estimate > free:
        raise DatasetError(f"{cache_dir}: not enough disk for the image cache: about {estimate / 2**30:.2f} GiB "
                           f"needed, {free / 2**30:.2f} GiB free (choose another --cache-dir, or --in-memory)")
    tmp = temp_sibling(folder, directory=True)
    try:
        shapes, offsets, sizes, crcs, offset = [], [], [], [], 0
        window = max(1, 2 * workers)
        with open(tmp / PIXELS, "wb") as f, ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ngp-cache") as pool:
            for start in range(0, len(paths), window):
                for img, size in pool.map(lambda p: decode(p, factor), paths[start : start + window]):
                    img = np.ascontiguousarray(img, dtype=np.uint8)
                    f.write(memoryview(img).cast("B"))
                    crcs.append(zlib.crc32(memoryview(img).cast("B")))
                    shapes.append(list(img.shape))
                    offsets.append(offset)
                    sizes.append(list(size))
                    offset += img.nbytes
            f.flush()
            os.fsync(f.fileno())
        index = {"version": CACHE_VERSION, "downscale": factor, "files": [str(Path(p).resolve()) for p in paths],
                 "shapes": shapes, "offsets": offsets, "sizes": sizes, "crc32": crcs}
        (tmp / INDEX).write_text(json.dumps(index))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    published = publish_folder(tmp, folder)
    return CachedImages(folder, verify=not published)


def publish_folder(tmp: Path, folder: Path, index: str = INDEX) -> bool:
    """Rename the completed cache `tmp` to `folder` (True); when another process published the
    same cache first (its `index` file exists), keep theirs and remove ours (False)."""
    try:
        os.rename(tmp, folder)
        return True
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not (folder / index).is_file():
            raise
        return False
