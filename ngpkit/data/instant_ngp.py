"""instant-ngp scenes: one transforms.json (or transforms_{train,val,test}.json carrying fl_x etc.).

Intrinsics: fl_x fl_y cx cy w h, or camera_angle_x / camera_angle_y (radians; a missing focal
length on one axis copies the other); OpenCV distortion k1 k2 p1 p2 (+ k3), or with is_fisheye
(or camera_model "OPENCV_FISHEYE") the equidistant model with k1 k2 k3 k4. Every one of these keys
may also appear in a frame, where it overrides the global value for that frame.

Coordinates, following instant-ngp: transform_matrix is camera-to-world in OpenGL axes (as in
Blender files); positions map into the scene frame as x' = x * scale + offset with the file's
`scale` and `offset` (instant-ngp's defaults 0.33 and (0.5, 0.5, 0.5) when absent), recorded as
the scene's Normalization. The region of interest is the unit cube [0, 1]^3 and the scene
reaches `aabb_scale` (default 1) times it about its centre 0.5 (`Scene.extent_scale`).
(instant-ngp additionally cycles the axes xyz -> yzx internally; we keep the file's axis order,
which leaves these cubes, and so the scene, unchanged.) Near/far per view enclose the whole
extent. The scene kind is detected from the cameras (`ngpkit.data.kinds`).

Frames may sit in any folder layout: file_path is relative to the json. A single transforms.json
has no split information: its frames are ordered by file_path and every 8th (0, 8, 16, ...) is
held out as "test", the rest are "train". RGBA images composite over white when the file sets
`white_transparent`, else over black; opaque images have background "none".
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path, PurePosixPath

import numpy as np

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, PINHOLE, Normalization
from ngpkit.data.background import default_background
from ngpkit.data.blender import frame_path, frame_pose, frames_of, split_files
from ngpkit.data.formats import DatasetFormat
from ngpkit.data.images import IMAGE_EXTENSIONS, resolve_image
from ngpkit.data.kinds import detect_kind
from ngpkit.data.masks import frame_mask, load_masks
from ngpkit.data.scene import Scene
from ngpkit.data.views import (
    ViewSpec,
    get_number,
    holdout_splits,
    load_views,
    near_far_from_aabb,
    normalize_views,
    read_json,
    splits_from_views,
)
from ngpkit.errors import DatasetError

NUMERIC_KEYS = (
    "fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
    "k1", "k2", "k3", "k4", "p1", "p2",
)  # fmt: skip
INTRINSIC_KEYS = NUMERIC_KEYS + ("is_fisheye", "camera_model")
# Keys that mark a split file as instant-ngp rather than plain Blender.
NGP_MARKERS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2", "aabb_scale", "scale", "offset")
DEFAULT_SCALE = 0.33
DEFAULT_OFFSET = (0.5, 0.5, 0.5)


def has_ngp_keys(data: dict) -> bool:
    """Whether a transforms json carries instant-ngp intrinsics or scene keys (globally or in a frame)."""
    if any(k in data for k in NGP_MARKERS):
        return True
    frames = data.get("frames")
    return isinstance(frames, list) and any(isinstance(f, dict) and any(k in f for k in NGP_MARKERS) for f in frames)


def frame_camera(values: dict, source: Path, where: str) -> dict:
    """Intrinsics and distortion of one frame from its merged (global + frame) values."""
    num = {k: get_number(values, k, source, where, default=None) for k in NUMERIC_KEYS}
    fisheye = bool(values.get("is_fisheye", False))
    model_name = values.get("camera_model")
    if model_name is not None:
        if model_name == "OPENCV_FISHEYE":
            fisheye = True
        elif model_name not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
            raise DatasetError(f"{source}: {where}: unsupported camera_model '{model_name}' (have OPENCV, OPENCV_FISHEYE, PINHOLE)")
    k = {name: num[name] or 0.0 for name in ("k1", "k2", "p1", "p2", "k3", "k4")}
    if fisheye:
        # Equidistant model: k1 k2 k3 k4, no tangential terms.
        dist, model = np.array([k["k1"], k["k2"], 0.0, 0.0, k["k3"], k["k4"]]), OPENCV_FISHEYE
    else:
        if k["k4"]:
            raise DatasetError(f"{source}: {where}: 'k4' is only used with is_fisheye")
        dist = np.array([k["k1"], k["k2"], k["p1"], k["p2"], k["k3"], 0.0])
        model = OPENCV if np.any(dist != 0) else PINHOLE
    w, h = num["w"], num["h"]
    return dict(
        fx=num["fl_x"],
        fy=num["fl_y"],
        angle_x=num["camera_angle_x"],
        angle_y=num["camera_angle_y"],
        cx=num["cx"],
        cy=num["cy"],
        width=None if w is None else int(round(w)),
        height=None if h is None else int(round(h)),
        model=model,
        dist=dist,
    )


def _scene_keys(data: dict, source: Path) -> tuple[float, tuple[float, float, float], float]:
    scale = get_number(data, "scale", source, default=DEFAULT_SCALE)
    aabb_scale = get_number(data, "aabb_scale", source, default=1.0)
    if not aabb_scale > 0:
        raise DatasetError(f"{source}: 'aabb_scale' must be positive, got {aabb_scale}")
    if not scale > 0:
        raise DatasetError(f"{source}: 'scale' must be positive, got {scale}")
    offset = data.get("offset", DEFAULT_OFFSET)
    try:
        offset_t = tuple(float(v) for v in offset)
    except (TypeError, ValueError):
        offset_t = ()
    if len(offset_t) != 3 or not np.all(np.isfinite(offset_t)):
        raise DatasetError(f"{source}: 'offset' must be a list of 3 numbers, got {offset!r}")
    return scale, offset_t, aabb_scale


def _view_name(rel: str) -> str:
    """"images/0001" for "./images/0001.jpg": the path without "." parts and image extension."""
    p = PurePosixPath(rel.replace("\\", "/"))
    if p.suffix.lower() in IMAGE_EXTENSIONS:
        p = p.with_suffix("")
    return "/".join(part for part in p.parts if part not in (".", "..", "/")) or rel


def frame_views(data: dict, source: Path, split: str | None, name_prefix: str,
                camera: Callable[[dict, Path, str], dict] = frame_camera) -> list[ViewSpec]:
    """One ViewSpec per frame of a transforms json: its image, pose, mask and the intrinsics that
    `camera` makes of its merged (global + frame) intrinsic keys."""
    base = {k: data[k] for k in INTRINSIC_KEYS if k in data}
    views = []
    for i, frame in enumerate(frames_of(data, source)):
        rel = frame_path(frame, source, i)
        where = f"frame {i}"
        merged = {**base, **{k: frame[k] for k in INTRINSIC_KEYS if k in frame}}
        views.append(
            ViewSpec(
                name=name_prefix + _view_name(rel),
                source=source,
                where=where,
                rel=rel,
                path=resolve_image(source.parent, rel),
                c2w=frame_pose(frame, source, i),
                split=split,
                mask_path=frame_mask(frame, source, where),
                **camera(merged, source, where),
            )
        )
    return views


def load_instant_ngp(path: Path, downscale: int = 1, strict: bool = False, allow_outside_paths: bool = False) -> Scene:
    """Read an instant-ngp scene: `path` is transforms.json, a folder holding it, or a folder of
    transforms_{split}.json files (see the module docstring for the conventions); every file a
    frame names must lie inside that folder unless `allow_outside_paths`."""
    if path.is_file():
        files = {None: path}
        root = path.parent
    elif (path / "transforms.json").is_file():
        files = {None: path / "transforms.json"}
        root = path
    else:
        files = split_files(path)
        root = path
        if not files:
            raise DatasetError(f"{path}: no transforms.json or transforms_{{train,val,test}}.json")
    views: list[ViewSpec] = []
    scene_keys = None
    first: Path | None = None
    white = False
    for split, source in files.items():
        data = read_json(source)
        keys = _scene_keys(data, source)
        if scene_keys is None:
            scene_keys, first = keys, source
        elif keys != scene_keys:
            raise DatasetError(f"{source}: scale/offset/aabb_scale {keys} differ from those of {first.name} {scene_keys}")
        white = white or bool(data.get("white_transparent", False))
        views += frame_views(data, source, split, "" if split is None else f"{split}/")
    single = None in files
    if single:
        views.sort(key=lambda v: v.rel)
    scale, offset, aabb_scale = scene_keys
    norm = Normalization(scale=scale, offset=offset)
    normalize_views(views, norm)
    views, images, cameras = load_views(views, downscale, strict, str(root), root, allow_outside_paths)
    aabb = np.array([[0.0] * 3, [1.0] * 3], dtype=np.float32)
    extent = np.array([[0.5 - 0.5 * aabb_scale] * 3, [0.5 + 0.5 * aabb_scale] * 3], dtype=np.float32)
    near, far = near_far_from_aabb(cameras.c2w.double().numpy(), extent)
    alpha = any(img.shape[-1] == 4 for img in images)
    background = "white" if white and alpha else default_background(images)
    return Scene(
        format="instant-ngp",
        root=root,
        names=[v.name for v in views],
        images=images,
        cameras=cameras,
        splits=holdout_splits(len(views)) if single else splits_from_views(views),
        aabb=aabb,
        near=near,
        far=far,
        kind=detect_kind(cameras.c2w.double().numpy(), alpha),
        background=background,
        extent_scale=float(aabb_scale),
        normalization=norm,
        masks=load_masks(views, images),
        meta={"aabb_scale": aabb_scale, "scale": scale, "offset": list(offset), "downscale": downscale},
    )


def _detect(path: Path) -> bool:
    """transforms.json (the file or a folder holding it), or transforms_{split}.json carrying
    instant-ngp keys."""
    if path.is_file():
        return path.suffix == ".json" and (path.name == "transforms.json" or has_ngp_keys(read_json(path)))
    if (path / "transforms.json").is_file():
        return True
    files = split_files(path)
    return bool(files) and any(has_ngp_keys(read_json(p)) for p in files.values())


FORMAT = DatasetFormat(
    name="instant-ngp",
    detect=_detect,
    load=load_instant_ngp,
    expects="transforms.json with fl_x/camera_angle_x",
)
