"""Image files for the dataset readers: find, read as uint8, area-downscale, load many in threads.

Images stay uint8 (H, W, 3 or 4) so that a large scene fits in memory; every reader goes through
`load_images`, which reads and downscales each file in a worker thread (PIL decoding releases the
GIL) and reports the original size so that size checks see the files as they are on disk. Large
captures (or any, with --cache-dir) are decoded once into the on-disk cache of
`ngpkit.data.image_store` instead of RAM; `load_images` then returns its `CachedImages`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.data.image_store import build_cache, current_storage, storage_for
from ngpkit.errors import DatasetError

# Extensions tried, in order, for a file_path written without one (nerf_synthetic style).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG", ".exr", ".EXR")
IMAGE_EXTENSIONS = {s.lower() for s in IMAGE_SUFFIXES} | {".tif", ".tiff", ".bmp", ".webp"}


def resolve_image(base: Path, rel: str) -> Path | None:
    """The image that `rel` (relative to `base`, possibly without extension) names, or None."""
    path = Path(rel)
    if not path.is_absolute():
        path = base / path
    if path.is_file():
        return path
    for suffix in IMAGE_SUFFIXES:
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file():
            return candidate
    return None


def inside_dataset(path: Path | None, root: Path, where: str, allow_outside: bool = False) -> Path | None:
    """`path`, a file that a dataset names (image, mask, depth map), when it resolves inside the
    dataset folder `root` (links followed) or `allow_outside` says any place will do; else a
    DatasetError naming `where` (the file and frame that name it) and the path. A dataset can
    then never make ngpkit read files elsewhere on the machine (`../../x`, `/etc/passwd`, a
    link out of the folder) unless its user says so. None (a missing file) passes."""
    if path is None or allow_outside:
        return path
    resolved, base = Path(path).resolve(), Path(root).resolve()
    if not resolved.is_relative_to(base):
        raise DatasetError(f"{where}: {resolved} is outside the dataset folder {base}; pass --allow-outside-paths "
                           "to read files outside it")
    return path


def list_images(folder: Path) -> list[Path]:
    """Image files directly in `folder`, sorted by name (the LLFF/COLMAP convention)."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    try:
        with Image.open(path) as img:
            return int(img.width), int(img.height)
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise DatasetError(f"{path}: cannot read image: {exc}") from None


def _to_uint8(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * 255
    if np.issubdtype(arr.dtype, np.integer):
        # 16-bit PNG / TIFF: keep the 8 most significant bits, rounded.
        return np.clip((arr.astype(np.float64) / 257.0).round(), 0, 255).astype(np.uint8)
    # Floating point (EXR, float TIFF): linear values in [0, 1].
    return (np.clip(np.nan_to_num(arr.astype(np.float32)), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def read_image(path: Path) -> np.ndarray:
    """Read `path` as uint8 (H, W, 3) or (H, W, 4); grey becomes RGB, grey+alpha becomes RGBA."""
    try:
        if path.suffix.lower() == ".exr":
            import imageio.v3 as iio

            arr = np.asarray(iio.imread(path))
        else:
            with Image.open(path) as img:
                if img.mode == "P":
                    img = img.convert("RGBA" if "transparency" in img.info else "RGB")
                elif img.mode in ("CMYK", "YCbCr", "HSV", "LAB", "1"):
                    img = img.convert("RGB")
                elif img.mode == "LA" or img.mode == "PA":
                    img = img.convert("RGBA")
                arr = np.array(img)  # a writable copy (np.asarray of a PIL image is read-only)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise DatasetError(f"{path}: cannot read image: {exc}") from None
    arr = _to_uint8(arr)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise DatasetError(f"{path}: unsupported image layout {arr.shape}")
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    elif arr.shape[2] == 2:
        arr = np.concatenate([np.repeat(arr[:, :, :1], 3, axis=2), arr[:, :, 1:]], axis=2)
    return np.ascontiguousarray(arr)


def downscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Area-average `img` by an integer `factor` (each output pixel is the mean of a factor x factor box).

    Rows and columns beyond a multiple of `factor` (right and bottom edge) are dropped, so pixel
    centres map exactly: output pixel i covers input pixels [factor*i, factor*i + factor), and the
    intrinsics scale by 1/factor (cx and cy included). RGBA sums are exact integers, rounded half
    up, averaged with premultiplied alpha, so that compositing the result over any background
    equals averaging the composited input (no dark fringes from the colour of transparent pixels).
    """
    if factor == 1:
        return img
    if factor < 1:
        raise ValueError(f"downscale factor must be >= 1, got {factor}")
    h, w, c = img.shape
    if h < factor or w < factor:
        raise DatasetError(f"image of {w}x{h} is too small for downscale {factor}")
    n = factor * factor
    if c == 4:
        alpha = img[..., 3:4]
        premult = _box_sum(img[..., :3] * alpha.astype(np.uint16), factor)  # 255 * 255 fits uint16
        alpha_sum = _box_sum(alpha, factor)
        plain = (_box_sum(img[..., :3], factor) + n // 2) // n
        rgb = np.where(alpha_sum > 0, (premult + alpha_sum // 2) // np.maximum(alpha_sum, 1), plain)
        return np.concatenate([rgb, (alpha_sum + n // 2) // n], axis=-1).astype(np.uint8)
    # RGB: PIL's box reduction in C (about 10x faster; its rounding may differ by one level).
    box = (0, 0, (w // factor) * factor, (h // factor) * factor)
    return np.array(Image.fromarray(img).reduce(factor, box=box))


def _box_sum(x: np.ndarray, k: int) -> np.ndarray:
    """uint32 sums over k x k boxes (strided adds: much faster than a reshaped reduction)."""
    h, w = x.shape[0] // k, x.shape[1] // k
    out = np.zeros((h, w) + x.shape[2:], dtype=np.uint32)
    for i in range(k):
        for j in range(k):
            out += x[i : h * k : k, j : w * k : k]
    return out


def _load_one(path: Path, factor: int) -> tuple[np.ndarray, tuple[int, int]]:
    img = read_image(path)
    size = (int(img.shape[1]), int(img.shape[0]))
    if size[0] < factor or size[1] < factor:
        raise DatasetError(f"{path}: image of {size[0]}x{size[1]} is too small for downscale {factor}")
    return downscale(img, factor), size


def load_images(paths: list[Path], factor: int = 1, workers: int | None = None
                ) -> tuple[Sequence[np.ndarray], list[tuple[int, int]]]:
    """Read and downscale every path in a thread pool.

    Returns the (downscaled) uint8 images, a list or, where the current `image_storage` says so,
    the on-disk `CachedImages`, and each file's original (width, height).
    """
    if not paths:
        return [], []
    if workers is None:
        workers = min(len(paths), max(2, min(8, (os.cpu_count() or 2) * 2)))
    if storage_for(paths, factor) == "cache":
        store = build_cache(paths, factor, _load_one, current_storage().folder(), workers)
        return store, list(store.sizes)
    if workers <= 1:
        results = [_load_one(p, factor) for p in paths]
    else:
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ngp-images") as pool:
            results = list(pool.map(lambda p: _load_one(p, factor), paths))
    return [r[0] for r in results], [r[1] for r in results]


def check_same_size(sizes: list[tuple[int, int]], labels: list[str], what: str) -> tuple[int, int]:
    """Raise DatasetError unless every size is equal; `labels` name each image in the message."""
    first = sizes[0]
    for size, label in zip(sizes, labels):
        if size != first:
            raise DatasetError(
                f"{what}: images of inconsistent sizes: {labels[0]} is {first[0]}x{first[1]} "
                f"but {label} is {size[0]}x{size[1]}"
            )
    return first


def image_folders(root: Path) -> dict[int, Path]:
    """Downscale factor -> folder for the LLFF / COLMAP layout: images/ (1), images_2/, images_4/, ..."""
    found = {}
    if (root / "images").is_dir():
        found[1] = root / "images"
    for p in root.glob("images_*"):
        suffix = p.name[len("images_") :]
        if p.is_dir() and suffix.isdigit() and int(suffix) >= 1:
            found[int(suffix)] = p
    return dict(sorted(found.items()))


def choose_image_folder(root: Path, downscale: int) -> tuple[Path, int, int]:
    """The folder to read for `downscale`: images_F with the largest F that divides it
    (images/ counts as F = 1). Returns (folder, F, remaining factor downscale // F)."""
    folders = image_folders(root)
    usable = [f for f in folders if downscale % f == 0]
    if not usable:
        have = ", ".join(p.name for p in folders.values()) or "none"
        hint = f"; use a downscale that is a multiple of {' or '.join(str(f) for f in folders)}" if folders else ""
        raise DatasetError(f"{root}: no image folder for downscale {downscale} (have: {have}){hint}")
    f = max(usable)
    return folders[f], f, downscale // f
