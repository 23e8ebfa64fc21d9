"""Input photos for `ngp process`: list a folder, read each file with its EXIF orientation applied,
check the set, and write the copies that structure from motion and training both read.

Neither pycolmap nor ngpkit's readers apply EXIF orientation, so a rotated phone photo is written
upright (JPEG stays JPEG, keeping its EXIF so COLMAP still sees the focal length; anything else
becomes PNG); a file that needs no change is copied byte for byte.
"""

from __future__ import annotations

import shutil
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from PIL import Image, ImageOps, UnidentifiedImageError

from ngpkit.errors import DatasetError

# Formats both pycolmap and ngpkit's reader decode; others are converted to PNG.
KEEP_FORMATS = {"JPEG", "PNG"}
KEEP_MODES = {"L", "RGB", "RGBA", "I;16"}
INPUT_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"}
MIN_IMAGES = 3
EXIF_ORIENTATION = 0x0112
EXIF_MAKE, EXIF_MODEL, EXIF_IFD, EXIF_FOCAL = 0x010F, 0x0110, 0x8769, 0x920A


@dataclass(frozen=True)
class InputImage:
    """One photo as written into the scene: its name in SCENE/images, where it came from, its
    upright size in pixels, and the EXIF (make, model, focal length) that says which camera took it."""

    name: str
    source: Path
    width: int
    height: int
    exif_camera: tuple[str, str, str] = ("", "", "")


def list_images(folder: Path) -> list[Path]:
    """Image files directly in `folder`, sorted by name; at least MIN_IMAGES of them."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder of images")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in INPUT_SUFFIXES)
    if len(paths) < MIN_IMAGES:
        raise DatasetError(
            f"{folder}: found {len(paths)} image(s) ({', '.join(sorted(INPUT_SUFFIXES))}); "
            f"structure from motion needs at least {MIN_IMAGES}, better 20 or more with overlapping views"
        )
    return paths


def _orientation(img: Image.Image) -> int:
    try:
        return int(img.getexif().get(EXIF_ORIENTATION, 1))
    except Exception:  # a malformed EXIF block: treat the pixels as upright
        return 1


def _exif_camera(img: Image.Image) -> tuple[str, str, str]:
    try:
        exif = img.getexif()
        focal = exif.get_ifd(EXIF_IFD).get(EXIF_FOCAL, "")
        return (str(exif.get(EXIF_MAKE, "")).strip(), str(exif.get(EXIF_MODEL, "")).strip(), str(focal))
    except Exception:
        return ("", "", "")


def _write_one(path: Path, dest: Path) -> InputImage:
    """Copy or re-encode `path` into `dest` upright; raise DatasetError naming an unreadable file."""
    try:
        with Image.open(path) as img:
            img.load()
            rotate = _orientation(img) != 1
            keep = img.format in KEEP_FORMATS and img.mode in KEEP_MODES and not rotate
            if keep:
                name = path.name
                size = img.size
                shutil.copyfile(path, dest / name)
            else:
                upright = ImageOps.exif_transpose(img)
                if upright.mode not in KEEP_MODES:
                    upright = upright.convert("RGBA" if "A" in upright.getbands() else "RGB")
                size = upright.size
                if img.format == "JPEG":
                    name = path.name
                    exif = upright.info.get("exif") or img.info.get("exif", b"")
                    upright.save(dest / name, "JPEG", quality=95, subsampling=0, exif=exif)
                else:
                    name = path.stem + ".png"
                    upright.save(dest / name, "PNG")
            camera = _exif_camera(img)
    except UnidentifiedImageError:
        raise DatasetError(f"{path}: unreadable image (not a format PIL decodes); fix or remove it") from None
    except Image.DecompressionBombError as exc:  # a header promising far more pixels than any photo
        raise DatasetError(f"{path}: refusing to decode: {str(exc).rstrip('.')}; a decompression bomb, or a photo far larger than "
                           "structure from motion needs (downscale it)") from None
    except (OSError, ValueError, SyntaxError) as exc:
        raise DatasetError(f"{path}: unreadable image ({exc}); fix or remove it") from None
    return InputImage(name=name, source=path, width=int(size[0]), height=int(size[1]), exif_camera=camera)


def camera_groups(images: list[InputImage], single_camera: bool) -> list[list[str]]:
    """Names of the images that share one camera: all of them, or one group per image size and
    EXIF camera (make, model, focal length), in order of first appearance."""
    if single_camera:
        return [[im.name for im in images]]
    groups: dict[tuple, list[str]] = {}
    for im in images:
        groups.setdefault((im.width, im.height, im.exif_camera), []).append(im.name)
    return list(groups.values())


def check_sizes(images: list[InputImage], single_camera: bool) -> None:
    """Mixed sizes: an error with one shared camera, else a warning naming the odd files (each
    size gets its own camera and the scene its per-frame intrinsics)."""
    sizes = Counter((im.width, im.height) for im in images)
    if len(sizes) < 2:
        return
    (w, h), _ = sizes.most_common(1)[0]
    odd = [im for im in images if (im.width, im.height) != (w, h)]
    listed = ", ".join(f"{im.source} ({im.width}x{im.height})" for im in odd[:5])
    more = f" and {len(odd) - 5} more" if len(odd) > 5 else ""
    text = f"mixed image sizes: most are {w}x{h} but {listed}{more}"
    if single_camera:
        raise DatasetError(f"{text}; --single-camera needs one size (resize them, or drop --single-camera)")
    warnings.warn(f"{text}; each size gets its own camera", stacklevel=2)


def prepare_images(paths: list[Path], dest: Path, single_camera: bool = False, progress: bool = True) -> list[InputImage]:
    """Write every photo of `paths` upright into the folder `dest`; check names and sizes."""
    from ngpkit.progress import bar

    dest.mkdir(parents=True, exist_ok=True)
    with bar(paths, desc="images", unit="img", enabled=progress) as shown:  # closed (its line ended) on errors too
        images = [_write_one(p, dest) for p in shown]
    seen: dict[str, Path] = {}
    for im in images:
        if im.name in seen:
            raise DatasetError(f"{im.source}: becomes {im.name}, as {seen[im.name]} does; rename one of them")
        seen[im.name] = im.source
    check_sizes(images, single_camera)
    return images
