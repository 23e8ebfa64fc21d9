"""The registry of dataset formats and the one entry point, `load_scene`.

Each reader module defines `FORMAT = DatasetFormat(...)`: a name, a `detect(path)` predicate, a
`load(path, downscale, strict, allow_outside_paths)` function and a line saying what files it
expects. `READERS`
lists the modules in detection order; adding a format is one new reader file plus one line here
(docs/design.md, "Adding a dataset format").
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ngpkit.data.background import BACKGROUNDS
from ngpkit.data.scene import SCENE_KINDS, Scene
from ngpkit.errors import DatasetError

# Detection order: the first format whose detect() accepts the path reads it.
READERS = (
    "ngpkit.data.nerfstudio",  # before instant-ngp: both read transforms.json (nerfstudio's has camera_model)
    "ngpkit.data.instant_ngp",
    "ngpkit.data.blender",
    "ngpkit.data.llff",
    "ngpkit.data.colmap",
)
ALIASES = {"nerf_synthetic": "blender", "instant_ngp": "instant-ngp", "ngp": "instant-ngp", "nerf": "instant-ngp", "ns": "nerfstudio"}


@dataclass(frozen=True)
class DatasetFormat:
    name: str
    detect: Callable[[Path], bool]  # True when `path` (a folder or file) holds this format
    # (path, downscale, strict, allow_outside_paths) -> Scene; files the dataset names must lie
    # inside its folder unless allow_outside_paths (ngpkit.data.images.inside_dataset)
    load: Callable[[Path, int, bool, bool], Scene]
    expects: str  # what the format's files are, for the "cannot detect" message


def formats() -> dict[str, DatasetFormat]:
    """name -> format, in detection order."""
    out = {}
    for module in READERS:
        fmt = importlib.import_module(module).FORMAT
        out[fmt.name] = fmt
    return out


def format_names() -> tuple[str, ...]:
    return tuple(formats())


def detect_format(path: str | Path) -> str:
    """The name of the format of the dataset at `path` (a folder, or a transforms json /
    poses_bounds.npy file): the first registered format that accepts it."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    registry = formats()
    for fmt in registry.values():
        if fmt.detect(path):
            return fmt.name
    expected = "; ".join(f"{f.expects} ({f.name})" for f in registry.values())
    raise DatasetError(f"{path}: cannot detect the dataset format: expected {expected}")


def load_scene(path: str | Path, downscale: int = 1, strict: bool = False, format: str | None = None,
               kind: str | None = None, background: str | None = None, allow_outside_paths: bool = False) -> Scene:
    """Load every view of every split of the dataset at `path`.

    downscale: integer factor; images are area-averaged and intrinsics scaled by 1/downscale.
    strict: a missing image file is an error (by default such frames are skipped with one warning).
    format: a registered format name (or alias) to skip detection.
    kind, background: override what the reader found (`Scene.kind`, `Scene.background`).
    allow_outside_paths: read images, masks and depth maps that the dataset's files name outside
    its folder (by default such a path is an error naming the frame and the path).
    """
    path = Path(path)
    registry = formats()
    name = detect_format(path) if format is None else ALIASES.get(format, format)
    if name not in registry:
        raise DatasetError(f"unknown dataset format '{format}' (have: {', '.join(registry)})")
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise DatasetError(f"{path}: downscale must be a positive integer, got {downscale!r}")
    if kind is not None and kind not in SCENE_KINDS:
        raise DatasetError(f"scene kind '{kind}' is not one of {', '.join(SCENE_KINDS)}")
    if background is not None and background not in BACKGROUNDS:
        raise DatasetError(f"background '{background}' is not one of {', '.join(BACKGROUNDS)}")
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    scene = registry[name].load(path, downscale, strict, allow_outside_paths)
    overrides = {k: v for k, v in (("kind", kind), ("background", background)) if v is not None}
    return dataclasses.replace(scene, **overrides) if overrides else scene
