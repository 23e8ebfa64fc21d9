"""Per-image masks: pixels to leave out of training and scoring (people, moving things).

Where masks come from (docs/scenes.md, "What a scene is"):
- transforms.json (instant-ngp, Blender): a `mask_path` per frame, relative to the json; a frame
  without one keeps every pixel;
- LLFF and COLMAP: a `masks/` folder beside `images/` holding a mask per image under the same
  name (or the same stem with another image extension, e.g. IMG_1.JPG -> IMG_1.png, or for
  numbered images the same number with other zero padding, e.g. 000012.png -> 012.png as DTU's
  masks are named); with a
  pre-downscaled images_F/ folder, masks_F/ is used where it exists. When the folder exists,
  every image needs its mask.
A mask is any image PIL reads (its luminance; 8- or 16-bit): black (below half intensity) =
ignore the pixel, white = keep it. It must be the size of its image or an integer multiple (a
full-resolution mask of a downscaled image); it is downscaled by min-pooling, so a pixel is
kept only when every pixel it covers is.

Masks are held bit-packed in memory (`Masks`, one bit per pixel: 1/24 of the RGB images), for
images in RAM and in the on-disk cache alike; `gather` looks pixels up without unpacking.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.data.images import IMAGE_EXTENSIONS
from ngpkit.errors import DatasetError


class Masks:
    """Bit-packed per-view masks; views without a mask keep every pixel."""

    def __init__(self, masks: Sequence[np.ndarray | None]):
        self.shapes = np.array([(0, 0) if m is None else m.shape for m in masks], dtype=np.int64)
        self.present = np.array([m is not None for m in masks])
        packed = [np.packbits(np.asarray(m, dtype=bool).ravel()) for m in masks if m is not None]
        sizes = np.array([0 if m is None else (m.size + 7) // 8 for m in masks], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.bits = np.concatenate(packed) if packed else np.zeros(0, np.uint8)
        self.kept = np.array([-1 if m is None else int(np.count_nonzero(m)) for m in masks], dtype=np.int64)

    def __len__(self) -> int:
        return len(self.present)

    def __getitem__(self, index: int) -> np.ndarray | None:
        """View `index`'s (H, W) bool mask (True = keep), None when it has none."""
        if not self.present[index]:
            return None
        h, w = (int(v) for v in self.shapes[index])
        start = int(self.offsets[index])
        return np.unpackbits(self.bits[start : start + (h * w + 7) // 8], count=h * w).reshape(h, w).astype(bool)

    @property
    def nbytes(self) -> int:
        return int(self.bits.nbytes)

    def gather(self, view: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Whether pixels (row, col) of views `view` (equal-length int arrays) are kept."""
        view, row, col = (np.asarray(a, dtype=np.int64) for a in (view, row, col))
        out = np.ones(len(view), dtype=bool)
        sel = self.present[view]
        if sel.any():
            flat = row[sel] * self.shapes[view[sel], 1] + col[sel]
            byte = self.bits[self.offsets[view[sel]] + (flat >> 3)]
            out[sel] = (byte >> (7 - (flat & 7))) & 1 == 1
        return out


def frame_mask(frame: dict, source: Path, where: str) -> Path | None:
    """A transforms.json frame's `mask_path` (relative to the json), checked to exist."""
    rel = frame.get("mask_path")
    if rel is None:
        return None
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{source}: {where}: 'mask_path' must be a file name, got {rel!r}")
    path = source.parent / rel
    if not path.is_file():
        raise DatasetError(f"{source}: {where}: mask_path {rel!r}: no such file {path}")
    return path


def mask_folder(root: Path, image_folder: Path) -> Path | None:
    """masks_F/ beside images_F/ when it exists, else masks/ (None when neither does)."""
    suffix = image_folder.name[len("images"):] if image_folder.name.startswith("images") else ""
    for name in (f"masks{suffix}", "masks"):
        if (root / name).is_dir():
            return root / name
    return None


def folder_mask(folder: Path, image_name: str) -> Path:
    """The mask of image `image_name` in `folder`: the same name, else the same stem with an image
    extension, else (numbered images) the image file of the same number; DatasetError naming the
    expected file when there is none."""
    same = folder / image_name
    if same.is_file():
        return same
    stem = Path(image_name).with_suffix("")
    for ext in sorted(IMAGE_EXTENSIONS):
        for candidate in (folder / f"{stem}{ext}", folder / f"{image_name}{ext}"):
            if candidate.is_file():
                return candidate
    if stem.name.isdigit() and int(stem.name) in _numbered_images(folder):
        return _numbered_images(folder)[int(stem.name)]
    raise DatasetError(f"{same}: missing mask for image {image_name} ({folder} must hold one per image, "
                       "black = ignore)")


@functools.lru_cache(maxsize=8)
def _numbered_images(folder: Path) -> dict[int, Path]:
    """The image files of `folder` whose stem is a number, by that number (listed once per folder)."""
    return {int(p.stem): p for p in sorted(folder.iterdir())
            if p.stem.isdigit() and p.suffix.lower() in IMAGE_EXTENSIONS}


def read_mask(path: Path, width: int, height: int, where: str) -> np.ndarray:
    """(height, width) bool: the mask file at `path` (True = keep), min-pooled down to the image
    size by an integer factor; DatasetError naming the file on a size it cannot match."""
    try:
        with Image.open(path) as im:
            arr = np.asarray(im.convert("I") if im.mode.startswith("I") else im.convert("L"))
            full = 65535 if im.mode.startswith("I") else 255
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot read the mask of {where}: {exc}") from None
    keep = arr >= (full + 1) // 2
    h, w = keep.shape
    factor = max(1, round(w / max(width, 1)))
    if w // factor != width or h // factor != height:
        raise DatasetError(f"{path}: mask of {where} is {w}x{h}, its image is {width}x{height} (a mask must be "
                           "the image's size or an integer multiple of it)")
    if factor > 1:
        keep = keep[: height * factor, : width * factor].reshape(height, factor, width, factor).all(axis=(1, 3))
    return keep


def load_masks(views: Sequence, images: Sequence[np.ndarray]) -> Masks | None:
    """The masks of the views kept by `load_views` (each view's `mask_path`), None when no view
    has one."""
    if not any(getattr(v, "mask_path", None) is not None for v in views):
        return None
    masks = []
    for v, img in zip(views, images):
        if v.mask_path is None:
            masks.append(None)
            continue
        masks.append(read_mask(v.mask_path, int(img.shape[1]), int(img.shape[0]), f"{v.source.name} {v.where}"))
    return Masks(masks)
