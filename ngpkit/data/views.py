"""What every reader shares: a per-view description, validation with clear errors, image loading
with the missing-file policy, intrinsics resolution and downscaling, splits and bounds.

A reader parses its files into `ViewSpec`s (pose already in OpenGL axes, intrinsics as declared
for the full-resolution files) and calls `load_views`, which
  1. drops views whose image is missing with ONE warning (or raises with strict=True),
     and replaces non-orthonormal rotations by the nearest rotation, with ONE warning,
  2. reads and area-downscales the images in a thread pool,
  3. checks sizes against the declared ones and within each size group,
  4. turns focal lengths / field-of-view angles into pixels and scales them by 1/downscale.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ngpkit.cameras import PINHOLE, Cameras, Normalization
from ngpkit.data.images import inside_dataset, load_images
from ngpkit.errors import DatasetError

SPLIT_ORDER = ("train", "val", "test")
HOLDOUT_EVERY = 8  # LLFF / mip-NeRF convention: views 0, 8, 16, ... are held out for testing


@dataclass
class ViewSpec:
    """One view as a reader found it, before its image is loaded."""

    name: str  # e.g. "train/r_0"
    source: Path  # the file that describes this view (for messages)
    where: str  # where in that file, e.g. "frame 3"
    rel: str  # the image path as written in the file
    path: Path | None  # the resolved image file, None when it does not exist
    c2w: np.ndarray  # (4, 4) float64, OpenGL axes, dataset frame
    split: str | None = None
    fx: float | None = None
    fy: float | None = None
    angle_x: float | None = None  # horizontal field of view (radians), used when fx is None
    angle_y: float | None = None
    cx: float | None = None  # default: width / 2
    cy: float | None = None
    width: int | None = None  # declared size of the file; the image must match it
    height: int | None = None
    model: int = PINHOLE
    dist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    size_group: str | None = None  # views with the same group must share one image size
    ref: Any = None  # the reader's own record for this view
    depth_path: Path | None = None  # optional ground-truth depth (.npy, float32 H x W)
    mask_path: Path | None = None  # optional mask (0 = leave the pixel out; ngpkit.data.masks)


# ----------------------------------------------------------------------------- file parsing


def read_json(path: Path) -> dict:
    """Parse a JSON object; malformed files raise DatasetError with the line and column."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


_MISSING = object()


def get_number(d: dict, key: str, source: Path, where: str = "", default: Any = _MISSING) -> float | None:
    """d[key] as a finite float; DatasetError names the file, place and key when it is absent or bad."""
    prefix = f"{source}: {where + ': ' if where else ''}"
    if key not in d or d[key] is None:
        if default is _MISSING:
            raise DatasetError(f"{prefix}missing key '{key}'")
        return default
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasetError(f"{prefix}'{key}' must be a number, got {value!r}")
    if not math.isfinite(value):
        raise DatasetError(f"{prefix}'{key}' is not finite ({value})")
    return float(value)


def parse_pose(value: Any, source: Path, where: str, key: str = "transform_matrix") -> np.ndarray:
    """A 3x4 or 4x4 camera-to-world matrix as float64 (4, 4); rejects NaN and singular rotations."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{source}: {where}: '{key}' is not a numeric matrix") from None
    if m.shape not in ((4, 4), (3, 4)):
        raise DatasetError(f"{source}: {where}: '{key}' must be 4x4 or 3x4, got shape {m.shape}")
    return check_pose(m, source, where, key)


def check_pose(m: np.ndarray, source: Path, where: str, key: str = "pose") -> np.ndarray:
    """Validate a (3|4, 4) camera-to-world matrix and return it as (4, 4) float64."""
    if m.shape[0] == 3:
        m = np.concatenate([m, np.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)
    if not np.all(np.isfinite(m)):
        raise DatasetError(f"{source}: {where}: '{key}' contains NaN or infinite values")
    det = float(np.linalg.det(m[:3, :3]))
    if not abs(det) > 1e-8:
        raise DatasetError(f"{source}: {where}: '{key}' is not invertible (rotation determinant {det:.3g})")
    if det < 0:
        raise DatasetError(f"{source}: {where}: '{key}' is a reflection (rotation determinant {det:.3g} < 0), not "
                           "a camera pose")
    return m


ORTHONORMAL_TOLERANCE = 1e-3  # max |R^T R - I| accepted as is (float32 round trips stay far below)


def orthonormalize_views(views: list[ViewSpec]) -> None:
    """Replace rotations that are not orthonormal (scaled or sheared axes would scale the rays'
    directions and so the scene's distances) by the nearest rotation (SVD, U V^T), in place,
    with ONE warning naming the frames; a reflection is an error."""
    fixed = []
    for v in views:
        rot = v.c2w[:3, :3]
        deviation = float(np.abs(rot.T @ rot - np.eye(3)).max())
        if deviation <= ORTHONORMAL_TOLERANCE:
            continue
        u, _, vt = np.linalg.svd(rot)
        nearest = u @ vt
        if np.linalg.det(nearest) < 0:
            raise DatasetError(f"{v.source}: {v.where}: the rotation is a reflection, not a camera pose")
        v.c2w = v.c2w.copy()
        v.c2w[:3, :3] = nearest
        fixed.append((v, deviation))
    if fixed:
        worst_view, worst = max(fixed, key=lambda f: f[1])
        listed = ", ".join(f"{v.where}" for v, _ in fixed[:3]) + (", ..." if len(fixed) > 3 else "")
        warnings.warn(f"{fixed[0][0].source}: {len(fixed)} of {len(views)} camera rotations are not orthonormal "
                      f"(largest |R^T R - I| = {worst:.3g}, {worst_view.where}); replaced by the nearest rotation: "
                      f"{listed}", stacklevel=3)


# ----------------------------------------------------------------------------- loading


def _missing_policy(views: list[ViewSpec], strict: bool, what: str) -> list[ViewSpec]:
    if not views:
        raise DatasetError(f"{what}: no frames")
    missing = [v for v in views if v.path is None]
    if not missing:
        return views
    first = missing[0]
    if strict:
        raise DatasetError(f"{first.source}: {first.where}: image not found: {first.rel} (strict mode)")
    if len(missing) == len(views):
        raise DatasetError(
            f"{what}: no usable frame: all {len(views)} images are missing "
            f"(first: {first.source}: {first.where}: {first.rel})"
        )
    listed = "; ".join(f"{v.source.name} {v.where}: {v.rel}" for v in missing[:3])
    more = ", ..." if len(missing) > 3 else ""
    warnings.warn(
        f"{what}: skipping {len(missing)} of {len(views)} frames whose image is missing: {listed}{more}",
        stacklevel=3,
    )
    return [v for v in views if v.path is not None]


def _check_sizes(views: list[ViewSpec], sizes: list[tuple[int, int]]) -> None:
    groups: dict[str, tuple[ViewSpec, tuple[int, int]]] = {}
    for v, (w, h) in zip(views, sizes):
        if v.width is not None and v.height is not None and (w, h) != (v.width, v.height):
            raise DatasetError(
                f"{v.source}: {v.where}: image {v.path} is {w}x{h} but the file declares {v.width}x{v.height}"
            )
        if v.size_group is None:
            continue
        if v.size_group not in groups:
            groups[v.size_group] = (v, (w, h))
            continue
        u, (gw, gh) = groups[v.size_group]
        if (w, h) != (gw, gh):
            raise DatasetError(
                f"{v.size_group}: images of inconsistent sizes: {u.path} ({u.where}) is {gw}x{gh} "
                f"but {v.path} ({v.where}) is {w}x{h}"
            )


def _focal(v: ViewSpec, w: int, h: int) -> tuple[float, float]:
    def from_angle(angle: float | None, extent: int, key: str) -> float | None:
        if angle is None:
            return None
        if not 0.0 < angle < math.pi:
            raise DatasetError(f"{v.source}: {v.where}: '{key}' must be in (0, pi) radians, got {angle}")
        return 0.5 * extent / math.tan(0.5 * angle)

    fx = v.fx if v.fx is not None else from_angle(v.angle_x, w, "camera_angle_x")
    fy = v.fy if v.fy is not None else from_angle(v.angle_y, h, "camera_angle_y")
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    if fx is None or fy is None:
        raise DatasetError(f"{v.source}: {v.where}: no focal length (fl_x, fl_y, camera_angle_x or camera_angle_y)")
    for key, value in (("fl_x", fx), ("fl_y", fy)):
        if not (math.isfinite(value) and value > 0):
            raise DatasetError(f"{v.source}: {v.where}: focal length {key} must be positive, got {value}")
    return fx, fy


def load_views(
    views: list[ViewSpec], downscale: int, strict: bool, what: str, root: Path | None = None,
    allow_outside_paths: bool = False,
) -> tuple[list[ViewSpec], list[np.ndarray], Cameras]:
    """Apply the missing-image policy, load and downscale images, check sizes, build Cameras.

    Returns the views kept, their uint8 images and their cameras (intrinsics for the downscaled
    images: focal lengths and principal point divided by `downscale`). With `root`, the dataset
    folder, every image, mask and depth map must lie inside it (`check_inside`) unless
    `allow_outside_paths`; nothing is read before that is checked.
    """
    if not isinstance(downscale, int) or downscale < 1:
        raise DatasetError(f"{what}: downscale must be a positive integer, got {downscale!r}")
    if root is not None:
        check_inside(views, root, allow_outside_paths)
    views = _missing_policy(views, strict, what)
    orthonormalize_views(views)
    images, sizes = load_images([v.path for v in views], downscale)
    _check_sizes(views, sizes)
    n = len(views)
    fx, fy, cx, cy = (np.empty(n) for _ in range(4))
    for i, (v, (w, h)) in enumerate(zip(views, sizes)):
        fx[i], fy[i] = _focal(v, w, h)
        cx[i] = w / 2.0 if v.cx is None else v.cx
        cy[i] = h / 2.0 if v.cy is None else v.cy
    s = 1.0 / downscale
    cameras = Cameras.create(
        c2w=np.stack([v.c2w for v in views]).astype(np.float32),
        fx=fx * s,
        fy=fy * s,
        cx=cx * s,
        cy=cy * s,
        width=np.array([img.shape[1] for img in images]),
        height=np.array([img.shape[0] for img in images]),
        model=np.array([v.model for v in views]),
        dist=np.stack([np.asarray(v.dist, dtype=np.float64) for v in views]),
    )
    return views, images, cameras


def check_inside(views: list[ViewSpec], root: Path, allow_outside_paths: bool = False) -> None:
    """DatasetError naming the frame and the path when a view's image, mask or depth map resolves
    outside the dataset folder `root` (`ngpkit.data.images.inside_dataset`)."""
    for v in views:
        for what, path in (("image", v.path), ("mask", v.mask_path), ("depth map", v.depth_path)):
            label = f"{what} {v.rel!r}" if what == "image" else what
            inside_dataset(path, root, f"{v.source}: {v.where}: {label}", allow_outside_paths)


def load_depths(views: list[ViewSpec], images: list[np.ndarray], downscale: int) -> list[np.ndarray] | None:
    """Ground-truth depth maps (.npy, H x W, 0 = no surface) when every view has one, else None
    (with a warning when only some have one); downscaled like the images (see downscale_depth)."""
    with_depth = [v for v in views if v.depth_path is not None]
    if not with_depth:
        return None
    if len(with_depth) != len(views):
        warnings.warn(f"{views[0].source}: only {len(with_depth)} of {len(views)} views have a depth map; ignoring depths", stacklevel=3)
        return None
    depths = []
    for v, img in zip(views, images):
        try:
            depth = np.load(v.depth_path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{v.source}: {v.where}: cannot read depth_path {v.depth_path}: {exc}") from None
        if depth.ndim == 3 and depth.shape[2] == 1:
            depth = depth[..., 0]
        depth = downscale_depth(np.asarray(depth, dtype=np.float32), downscale)
        if depth.shape != img.shape[:2]:
            raise DatasetError(f"{v.source}: {v.where}: depth {v.depth_path} has shape {depth.shape}, image {img.shape[:2]}")
        depths.append(depth)
    return depths


def downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Mean of the valid (> 0) depths in each factor x factor box, 0 where none is valid."""
    if factor == 1:
        return depth
    h, w = depth.shape[0] // factor, depth.shape[1] // factor
    box = depth[: h * factor, : w * factor].reshape(h, factor, w, factor)
    valid = box > 0
    count = valid.sum(axis=(1, 3))
    total = np.where(valid, box, 0.0).sum(axis=(1, 3))
    return np.where(count > 0, total / np.maximum(count, 1), 0.0).astype(np.float32)


# ----------------------------------------------------------------------------- splits and bounds


def splits_from_views(views: list[ViewSpec]) -> dict[str, np.ndarray]:
    """Split name -> int64 indices, from each view's `split` (train, val, test first)."""
    names = sorted({v.split for v in views if v.split}, key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else 99, s))
    return {s: np.array([i for i, v in enumerate(views) if v.split == s], dtype=np.int64) for s in names}


def holdout_splits(n: int, every: int = HOLDOUT_EVERY) -> dict[str, np.ndarray]:
    """Views 0, every, 2*every, ... -> "test", the rest -> "train" (a single view is train only)."""
    idx = np.arange(n, dtype=np.int64)
    if n < 2:
        return {"train": idx}
    return {"train": idx[idx % every != 0], "test": idx[idx % every == 0]}


def near_far_from_aabb(c2w: np.ndarray, aabb: np.ndarray, min_fraction: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per-view bounds that enclose the box: near = distance from the camera centre to the box
    (at least min_fraction of its diagonal, for cameras inside it), far = to its farthest corner."""
    centres = np.asarray(c2w, dtype=np.float64)[:, :3, 3]
    lo, hi = np.asarray(aabb[0], np.float64), np.asarray(aabb[1], np.float64)
    outside = np.maximum(np.maximum(lo - centres, centres - hi), 0.0)
    near = np.linalg.norm(outside, axis=1)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    far = np.linalg.norm(centres[:, None, :] - corners[None], axis=2).max(axis=1)
    near = np.maximum(near, min_fraction * float(np.linalg.norm(hi - lo)))
    return near.astype(np.float32), far.astype(np.float32)


def normalize_views(views: list[ViewSpec], norm: Normalization) -> None:
    """Map every view's pose into the scene frame in place (float64)."""
    if not views:
        return
    c2w = torch.as_tensor(np.stack([v.c2w for v in views]), dtype=torch.float64)
    out = norm.apply_to_c2w(c2w).numpy()
    for v, m in zip(views, out):
        v.c2w = m
