"""Format detection and the one entry point, `load_scene`."""

from __future__ import annotations

from pathlib import Path

from ngpkit.data.scene import Scene
from ngpkit.errors import DatasetError

FORMATS = ("blender", "instant-ngp", "llff", "colmap")
_ALIASES = {"nerf_synthetic": "blender", "instant_ngp": "instant-ngp", "ngp": "instant-ngp", "nerf": "instant-ngp"}


def detect_format(path: str | Path) -> str:
    """The format of the dataset at `path` (a folder, or a transforms json / poses_bounds.npy file).

    In order: transforms.json -> "instant-ngp"; transforms_{split}.json -> "instant-ngp" when
    they carry instant-ngp keys (fl_x, w, aabb_scale, ...), else "blender"; poses_bounds.npy ->
    "llff"; a COLMAP model in sparse/0, sparse or the folder -> "colmap".
    """
    from ngpkit.data.blender import split_files
    from ngpkit.data.colmap import find_sparse
    from ngpkit.data.instant_ngp import has_ngp_keys
    from ngpkit.data.views import read_json

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    if path.is_file():
        if path.name == "poses_bounds.npy":
            return "llff"
        if path.suffix == ".json":
            return "instant-ngp" if path.name == "transforms.json" or has_ngp_keys(read_json(path)) else "blender"
        raise DatasetError(f"{path}: not a dataset file (expected a folder, transforms*.json or poses_bounds.npy)")
    if (path / "transforms.json").is_file():
        return "instant-ngp"
    files = split_files(path)
    if files:
        return "instant-ngp" if any(has_ngp_keys(read_json(p)) for p in files.values()) else "blender"
    if (path / "poses_bounds.npy").is_file():
        return "llff"
    if find_sparse(path) is not None:
        return "colmap"
    raise DatasetError(
        f"{path}: cannot detect the dataset format: expected transforms.json (instant-ngp), "
        "transforms_{train,val,test}.json (Blender), poses_bounds.npy (LLFF) or a COLMAP model in sparse/0"
    )


def load_scene(path: str | Path, downscale: int = 1, strict: bool = False, format: str | None = None) -> Scene:
    """Load every view of every split of the dataset at `path`.

    downscale: integer factor; images are area-averaged and intrinsics scaled by 1/downscale.
    strict: a missing image file is an error (by default such frames are skipped with one warning).
    format: one of FORMATS to skip detection.
    """
    path = Path(path)
    fmt = detect_format(path) if format is None else _ALIASES.get(format, format)
    if fmt not in FORMATS:
        raise DatasetError(f"unknown dataset format '{format}' (have: {', '.join(FORMATS)})")
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise DatasetError(f"{path}: downscale must be a positive integer, got {downscale!r}")
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    if fmt == "instant-ngp":
        from ngpkit.data.instant_ngp import load_instant_ngp

        return load_instant_ngp(path, downscale, strict)
    root = path.parent if path.is_file() else path
    if fmt == "blender":
        from ngpkit.data.blender import load_blender

        return load_blender(root, downscale, strict)
    if fmt == "llff":
        from ngpkit.data.llff import load_llff

        return load_llff(root, downscale, strict)
    from ngpkit.data.colmap import load_colmap

    return load_colmap(root, downscale, strict)
