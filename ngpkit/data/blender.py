"""Blender / nerf_synthetic scenes: transforms_{train,val,test}.json with camera_angle_x.

Each split file holds `camera_angle_x` (horizontal field of view, radians) and `frames` with a
`file_path` (relative to the json, usually without extension: "./train/r_0") and a 4x4
`transform_matrix` that is already camera-to-world in OpenGL axes. Focal length
f = 0.5 W / tan(0.5 camera_angle_x), principal point at the image centre. The scenes are RGBA
renders on a transparent background, composited over white, with near 2, far 6 and the object
inside [-1.5, 1.5]^3 (the lego convention of the NeRF paper). A frame may name a ground-truth
depth map in `depth_path` (.npy, float32 H x W, 0 where the ray misses; its json's `depth_type`
says what it measures, kept in meta["depth_type"]); depths load when every view has one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngpkit.data.formats import DatasetFormat
from ngpkit.data.images import IMAGE_EXTENSIONS, resolve_image
from ngpkit.data.masks import frame_mask, load_masks
from ngpkit.data.scene import Scene
from ngpkit.data.views import (
    SPLIT_ORDER,
    ViewSpec,
    get_number,
    load_depths,
    load_views,
    parse_pose,
    read_json,
    splits_from_views,
)
from ngpkit.errors import DatasetError

NEAR, FAR = 2.0, 6.0
AABB = np.array([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]], dtype=np.float32)


def split_files(root: Path) -> dict[str, Path]:
    """The transforms_{split}.json files present in `root`, train/val/test first."""
    found = {s: root / f"transforms_{s}.json" for s in SPLIT_ORDER if (root / f"transforms_{s}.json").is_file()}
    for p in sorted(root.glob("transforms_*.json")):
        split = p.stem[len("transforms_") :]
        if split and split not in found:
            found[split] = p
    return found


def frames_of(data: dict, source: Path) -> list:
    frames = data.get("frames")
    if frames is None:
        raise DatasetError(f"{source}: missing key 'frames'")
    if not isinstance(frames, list):
        raise DatasetError(f"{source}: 'frames' must be a list, got {type(frames).__name__}")
    return frames


def frame_path(frame, source: Path, index: int) -> str:
    if not isinstance(frame, dict):
        raise DatasetError(f"{source}: frame {index}: expected an object, got {type(frame).__name__}")
    rel = frame.get("file_path")
    if rel is None:
        raise DatasetError(f"{source}: frame {index}: missing key 'file_path'")
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{source}: frame {index}: 'file_path' must be a non-empty string, got {rel!r}")
    return rel


def frame_pose(frame: dict, source: Path, index: int) -> np.ndarray:
    if "transform_matrix" not in frame:
        raise DatasetError(f"{source}: frame {index}: missing key 'transform_matrix'")
    return parse_pose(frame["transform_matrix"], source, f"frame {index}")


def view_name(split: str, rel: str) -> str:
    """"train/r_0" for "./train/r_0" or "./train/r_0.png"."""
    p = Path(rel)
    return f"{split}/{p.stem if p.suffix.lower() in IMAGE_EXTENSIONS else p.name}"


def _depth_path(frame: dict, source: Path, index: int) -> Path | None:
    """The frame's `depth_path` (a .npy depth map relative to the json), if it has one."""
    rel = frame.get("depth_path")
    if rel is None:
        return None
    path = source.parent / rel if isinstance(rel, str) else None
    if path is None or path.suffix != ".npy" or not path.is_file():
        raise DatasetError(f"{source}: frame {index}: depth_path {rel!r} is not an existing .npy file")
    return path


def load_blender(root: Path, downscale: int = 1, strict: bool = False, allow_outside_paths: bool = False) -> Scene:
    """Read every transforms_{split}.json in `root` (a folder, or one of those files) into one
    Scene (see the module docstring); every file a frame names must lie inside that folder unless
    `allow_outside_paths`."""
    root = root.parent if root.is_file() else root
    files = split_files(root)
    if not files:
        raise DatasetError(f"{root}: no transforms_{{train,val,test}}.json")
    views: list[ViewSpec] = []
    angles: dict[str, float] = {}
    depth_types: dict[str, str] = {}
    for split, source in files.items():
        data = read_json(source)
        angle = get_number(data, "camera_angle_x", source)
        angles[split] = angle
        if "depth_type" in data:
            depth_types[split] = str(data["depth_type"])
        for i, frame in enumerate(frames_of(data, source)):
            rel = frame_path(frame, source, i)
            views.append(
                ViewSpec(
                    name=view_name(split, rel),
                    source=source,
                    where=f"frame {i}",
                    rel=rel,
                    path=resolve_image(source.parent, rel),
                    c2w=frame_pose(frame, source, i),
                    split=split,
                    angle_x=angle,
                    size_group=str(source),
                    depth_path=_depth_path(frame, source, i),
                    mask_path=frame_mask(frame, source, f"frame {i}"),
                )
            )
    views, images, cameras = load_views(views, downscale, strict, str(root), root, allow_outside_paths)
    depths = load_depths(views, images, downscale)
    masks = load_masks(views, images)
    n = len(views)
    return Scene(
        format="blender",
        root=root,
        names=[v.name for v in views],
        images=images,
        cameras=cameras,
        splits=splits_from_views(views),
        aabb=AABB.copy(),
        near=np.full(n, NEAR, dtype=np.float32),
        far=np.full(n, FAR, dtype=np.float32),
        kind="object",
        background="white",
        depths=depths,
        masks=masks,
        meta={"camera_angle_x": angles, "downscale": downscale, **({"depth_type": depth_types} if depth_types else {})},
    )


def _detect(path: Path) -> bool:
    """transforms_{split}.json files (or one of them) without instant-ngp keys."""
    from ngpkit.data.instant_ngp import has_ngp_keys
    from ngpkit.data.views import read_json

    if path.is_file():
        return path.suffix == ".json" and path.name.startswith("transforms_") and not has_ngp_keys(read_json(path))
    files = split_files(path)
    return bool(files) and not any(has_ngp_keys(read_json(p)) for p in files.values())


FORMAT = DatasetFormat(
    name="blender",
    detect=_detect,
    load=load_blender,
    expects="transforms_{train,val,test}.json with camera_angle_x",
)
