"""RUN/scene.json: the scene a radiance run was trained on, without its images.

Rendering, exporting and viewing need the cameras (poses, intrinsics, lens model, image sizes),
view names and splits, near/far, and what the scene is (kind, background, aabb, extent, the
dataset-to-scene normalisation), not the pixels; so a run keeps them and reopens from them after
its dataset moved or on another machine. Values are stored as JSON numbers that read back to the
same float32 values, so a render from scene.json equals one from the dataset.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ngpkit.cameras import DIST_NAMES, MODEL_NAMES, Cameras, Normalization
from ngpkit.cameras.paths import PIXEL_BYTES
from ngpkit.data.background import BACKGROUNDS
from ngpkit.data.scene import SCENE_KINDS, Scene
from ngpkit.errors import NgpError, RunError
from ngpkit.memory import Need, check_needs
from ngpkit.runio import read_json, write_json

SCENE = "scene.json"
SCENE_FORMAT = 1
_CAMERA_FIELDS = ("c2w", "fx", "fy", "cx", "cy", "width", "height", "model", "dist")
_SCENE_FIELDS = ("reader", "root", "names", "splits", "cameras", "near", "far", "aabb", "kind", "background",
                 "extent_scale", "normalization")


def scene_to_dict(scene: Scene) -> dict:
    """The JSON form of a scene's views and semantics (no images, no depths)."""
    cams = scene.cameras
    sizes = sorted({(int(w), int(h)) for w, h in zip(cams.width.tolist(), cams.height.tolist())})
    return {
        "format": SCENE_FORMAT,
        "reader": scene.format,
        "root": str(scene.root),
        "names": list(scene.names),
        "splits": {name: [int(i) for i in idx] for name, idx in scene.splits.items()},
        "cameras": {name: getattr(cams, name).tolist() for name in _CAMERA_FIELDS},
        "near": np.asarray(scene.near, dtype=np.float32).tolist(),
        "far": np.asarray(scene.far, dtype=np.float32).tolist(),
        "aabb": np.asarray(scene.aabb, dtype=np.float32).tolist(),
        "kind": scene.kind,
        "background": scene.background,
        "extent_scale": scene.extent_scale,
        "normalization": scene.normalization.to_dict(),
        "image_sizes": [list(s) for s in sizes],
        "channels": int(scene.images[0].shape[-1]) if len(scene.images) else None,
    }


def scene_from_dict(d: dict, where: str) -> Scene:
    """The scene of `scene_to_dict` with no images (`scene.images` is empty); RunError naming
    `where` and the field when something is missing or malformed (`check_scene_dict`)."""
    if not isinstance(d, dict) or d.get("format") != SCENE_FORMAT:
        raise RunError(f"{where}: not a scene file of this ngpkit version (format "
                       f"{d.get('format') if isinstance(d, dict) else '?'}, expected {SCENE_FORMAT})")
    check_scene_dict(d, where)
    try:
        c = d["cameras"]
        cameras = Cameras(**{name: torch.tensor(c[name], dtype=torch.int64 if name in ("width", "height", "model")
                                                else torch.float32) for name in _CAMERA_FIELDS})
        n = len(d["names"])
        if len(cameras) != n or len(d["near"]) != n or len(d["far"]) != n:
            raise RunError(f"{where}: {n} names but {len(cameras)} cameras, {len(d['near'])} near and "
                           f"{len(d['far'])} far values")
        return Scene(format=str(d["reader"]), root=Path(d["root"]), names=[str(s) for s in d["names"]], images=[],
                     cameras=cameras, splits={k: np.asarray(v, dtype=np.int64) for k, v in d["splits"].items()},
                     aabb=np.asarray(d["aabb"], dtype=np.float32), near=np.asarray(d["near"], dtype=np.float32),
                     far=np.asarray(d["far"], dtype=np.float32), kind=d["kind"], background=d["background"],
                     extent_scale=None if d["extent_scale"] is None else float(d["extent_scale"]),
                     normalization=Normalization.from_dict(d["normalization"]))
    except KeyError as exc:
        raise RunError(f"{where}: missing field {exc}") from exc
    except (TypeError, ValueError, RuntimeError) as exc:
        raise RunError(f"{where}: malformed scene ({exc})") from exc


def check_scene_dict(d: dict, where: str, available: int | None = None) -> None:
    """RunError naming `where` and the first bad field of a scene.json (a damaged or hand-edited
    file): views, splits and every camera value are checked (finite positive focal lengths,
    rigid camera-to-world matrices, image sizes in [1, MAX_SIDE], near < far, a known kind and
    background, a valid normalization), and the render buffers of its largest view are refused
    up front when they exceed the memory available (`available`: default what is free now)."""
    from ngpkit.tasks.data_records import check_normalization

    missing = [key for key in _SCENE_FIELDS if key not in d]
    if missing:
        raise RunError(f"{where}: missing field '{missing[0]}'")
    names, c = d["names"], d["cameras"]
    if not isinstance(c, dict):
        raise RunError(f"{where}: cameras: expected an object of per-view values, got {_short(c)}")
    missing = [key for key in _CAMERA_FIELDS if key not in c]
    if missing:
        raise RunError(f"{where}: missing field '{missing[0]}' (in cameras)")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise RunError(f"{where}: names: expected a non-empty list of view names, got {_short(names)}")
    n = len(names)
    counts = [len(v) if isinstance(v, list) else n for v in (c["c2w"], d["near"], d["far"])]
    if counts != [n] * 3:
        raise RunError(f"{where}: {n} names but {counts[0]} cameras, {counts[1]} near and {counts[2]} far values")
    view = _ViewField(where, names)
    c2w = view.numbers(c["c2w"], "cameras.c2w", (4, 4))
    for i, m in enumerate(c2w):
        rot = m[:3, :3]
        if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0)) or np.abs(rot.T @ rot - np.eye(3)).max() > RIGID_TOLERANCE \
                or np.linalg.det(rot) < 0:
            raise RunError(f"{where}: cameras.c2w[{i}] {view.named(i)}is not a rigid camera-to-world matrix (a "
                           "rotation and a translation; all zeros, scaled, sheared or mirrored)")
    for key in ("fx", "fy"):
        view.check(view.numbers(c[key], f"cameras.{key}"), f"cameras.{key}", lambda v: v > 0, "positive")
    for key in ("cx", "cy"):
        view.numbers(c[key], f"cameras.{key}")
    view.numbers(c["dist"], "cameras.dist", (len(DIST_NAMES),))
    sizes = {}
    for key in ("width", "height"):
        sizes[key] = view.check(view.numbers(c[key], f"cameras.{key}"), f"cameras.{key}",
                                lambda v: v == np.round(v) and 1 <= v <= MAX_SIDE, f"a whole number in [1, {MAX_SIDE}]")
    view.check(view.numbers(c["model"], "cameras.model"), "cameras.model", lambda v: v in MODEL_NAMES,
               f"a camera model ({', '.join(f'{k} {v}' for k, v in MODEL_NAMES.items())})")
    near, far = view.numbers(d["near"], "near"), view.numbers(d["far"], "far")
    view.check(near, "near", lambda v: v >= 0, "at least 0")
    bad = np.flatnonzero(far <= near)
    if bad.size:
        raise RunError(f"{where}: far[{bad[0]}] {view.named(bad[0])}is {far[bad[0]]:g}, not beyond its near "
                       f"{near[bad[0]]:g}")
    _check_splits(d["splits"], n, where)
    aabb = _numbers(d["aabb"], where, "aabb", (2, 3))
    if not (aabb[0] < aabb[1]).all():
        raise RunError(f"{where}: aabb: its minimum {aabb[0].tolist()} is not below its maximum {aabb[1].tolist()}")
    for key, allowed in (("kind", SCENE_KINDS), ("background", BACKGROUNDS)):
        if d[key] not in allowed:
            raise RunError(f"{where}: {key}: {_short(d[key])} is not one of {', '.join(allowed)}")
    extent = d["extent_scale"]
    if extent is not None and not (_is_number(extent) and math.isfinite(extent) and extent > 0):
        raise RunError(f"{where}: extent_scale: expected a positive number or null, got {_short(extent)}")
    try:
        check_normalization(d["normalization"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{where}: normalization: malformed ({type(exc).__name__}: {str(exc)[:160]})") from None
    largest = int(np.argmax(sizes["width"] * sizes["height"]))
    w, h = int(sizes["width"][largest]), int(sizes["height"][largest])
    try:
        check_needs([Need("one view's render buffers", w * h * PIXEL_BYTES, f"{w}x{h}, view {names[largest]!r}")],
                    f"{where}: rendering its views", "cpu", available, "if its image sizes (cameras.width, "
                    "cameras.height) are wrong, pass --data DATASET to use the dataset's cameras")
    except NgpError as exc:
        raise RunError(str(exc)) from None


MAX_SIDE = 1 << 16  # pixels a side of a stored camera: beyond any capture (a damaged or hand-edited file)
RIGID_TOLERANCE = 1e-3  # max |R^T R - I| of a stored rotation (the readers store orthonormal ones)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _numbers(value: Any, where: str, field: str, shape: tuple[int, ...], named=lambda i: "") -> np.ndarray:
    """`value` as a float64 array of `shape` (-1: any length) of finite numbers; RunError naming
    the field (the first bad entry, and `named(its first index)`) otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RunError(f"{where}: {field}: expected {'x'.join(map(str, shape))} numbers, got {_short(value)}") from None
    if arr.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, arr.shape)):
        want = "x".join("N" if s == -1 else str(s) for s in shape)
        raise RunError(f"{where}: {field}: expected {want} numbers, got shape {'x'.join(map(str, arr.shape))}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        index = "".join(f"[{i}]" for i in bad[0])
        raise RunError(f"{where}: {field}{index} {named(bad[0][0])}is not a finite number ({arr[tuple(bad[0])]})")
    return arr


class _ViewField:
    """Per-view fields of one scene file: N values each (N = its view count), named by view."""

    def __init__(self, where: str, names: list[str]):
        self.where, self.names = where, names

    def named(self, i: int) -> str:
        return f"(view {self.names[int(i)]!r}) "

    def numbers(self, value: Any, field: str, tail: tuple[int, ...] = ()) -> np.ndarray:
        arr = _numbers(value, self.where, field, (-1, *tail), self.named)
        if len(arr) != len(self.names):
            raise RunError(f"{self.where}: {field}: {len(arr)} values for {len(self.names)} views")
        return arr

    def check(self, arr: np.ndarray, field: str, ok, what: str) -> np.ndarray:
        good = np.array([bool(ok(v)) for v in arr.tolist()], dtype=bool)
        if not good.all():
            i = int(np.flatnonzero(~good)[0])
            raise RunError(f"{self.where}: {field}[{i}] {self.named(i)}is {arr[i]:g}, not {what}")
        return arr


def _check_splits(splits: Any, n: int, where: str) -> None:
    """Split name -> view indices, each a whole number in [0, n)."""
    if not isinstance(splits, dict):
        raise RunError(f"{where}: splits: expected an object of split name -> view indices, got {_short(splits)}")
    for name, idx in splits.items():
        if not isinstance(idx, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx):
            raise RunError(f"{where}: splits.{name}: expected a list of view indices, got {_short(idx)}")
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise RunError(f"{where}: splits.{name}: view index {bad[0]} is out of range (the file has {n} views, "
                           f"0..{n - 1})")


def write_scene(run_dir: Path, scene: Scene) -> Path:
    path = Path(run_dir) / SCENE
    write_json(path, scene_to_dict(scene))
    return path


def read_scene(run_dir: Path) -> Scene | None:
    """The run's scene without images, or None when the run has no scene.json (older runs)."""
    path = Path(run_dir) / SCENE
    if not path.is_file():
        return None
    return scene_from_dict(read_json(path), str(path))
