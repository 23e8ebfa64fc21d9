"""Camera-path JSON files: read them into cameras in the method's frame, and write any path
back in the same format (so a rendered path can be edited and re-rendered with `--path file`).

Camera-path JSON (coordinates in the dataset's own world frame, i.e. those of its
transforms.json / poses files; `load_camera_path` maps them into the method's frame with the
rig's Normalization):

    {
      "fps": 30,                       optional, default 30
      "width": 800, "height": 800,     optional, default the training resolution
      "up": [0, 0, 1],                 optional world up for "look_at" frames
                                       (default: the training cameras' mean up vector)
      "fov_deg": 40.0,                 optional default VERTICAL field of view in degrees
                                       (default: the training cameras' vertical field of view)
      "frames": [                      one or more; each gives its pose in exactly one way:
        {"position": [x, y, z], "look_at": [x, y, z], "up": [x, y, z] (optional)},
        {"position": [x, y, z], "rotation": 3x3 camera-to-world rotation (OpenGL axes)},
        {"c2w": 4x4 (or 3x4) camera-to-world matrix (OpenGL axes)},
        ... each frame may add "fov_deg" (vertical, degrees) and "time" (seconds)
      ]
    }

nerfstudio's `camera_path.json` (its viewer's render panel) is read too, as the same path
(`ngpkit.cameras.nerfstudio_path`).

"time" is given on every frame or on none. Without times the frames are rendered as listed
(or, when a frame count is requested, resampled along a spline through them). With times they
are keyframes: the video samples them every 1 / fps seconds from the first to the last time
(positions and field of view by Catmull-Rom, orientations by a rotation spline).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ngpkit.cameras.nerfstudio_path import from_nerfstudio, is_nerfstudio_path
from ngpkit.cameras.paths import (
    DEFAULT_FPS,
    catmull_rom,
    check_frames,
    check_path_size,
    interpolate_poses,
    output_size,
    pinhole_cameras,
)
from ngpkit.cameras.poses import look_at
from ngpkit.cameras.rig import CameraRig
from ngpkit.cameras.types import Cameras
from ngpkit.errors import NgpError

_TOP_KEYS = {"fps", "width", "height", "up", "fov_deg", "frames"}
_FRAME_KEYS = {"position", "look_at", "up", "rotation", "c2w", "fov_deg", "time"}


def _vector(value, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64) if isinstance(value, list) else None
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise NgpError(f"{where}: expected a list of {n} finite numbers, got {json.dumps(value)[:80]}")
    return arr


def _matrix(value, shapes: tuple[tuple[int, int], ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape not in shapes or not np.all(np.isfinite(arr)):
        want = " or ".join(f"{r}x{c}" for r, c in shapes)
        raise NgpError(f"{where}: expected a {want} matrix of finite numbers")
    rot = arr[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-3 or np.linalg.det(rot) < 0:
        raise NgpError(f"{where}: the rotation part is not a proper rotation (orthonormal, det +1)")
    return arr


def _number(value, where: str, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise NgpError(f"{where}: expected a number, got {json.dumps(value)[:40]}")
    if positive and value <= 0:
        raise NgpError(f"{where}: must be positive, got {value}")
    return float(value)


def _frame_pose(frame: dict, where: str, up: np.ndarray) -> np.ndarray:
    given = [k for k in ("c2w", "rotation", "look_at") if k in frame]
    if len(given) != 1:
        raise NgpError(f"{where}: give exactly one of 'c2w', 'rotation' (+ 'position') or 'look_at' "
                       f"(+ 'position'), got {given or 'none'}")
    if given[0] == "c2w":
        m = _matrix(frame["c2w"], ((4, 4), (3, 4)), f"{where}.c2w")
        c2w = np.eye(4)
        c2w[:3, :4] = m[:3, :4]
        return c2w
    if "position" not in frame:
        raise NgpError(f"{where}: '{given[0]}' needs 'position'")
    position = _vector(frame["position"], 3, f"{where}.position")
    if given[0] == "rotation":
        c2w = np.eye(4)
        c2w[:3, :3] = _matrix(frame["rotation"], ((3, 3),), f"{where}.rotation")
        c2w[:3, 3] = position
        return c2w
    target = _vector(frame["look_at"], 3, f"{where}.look_at")
    frame_up = _vector(frame["up"], 3, f"{where}.up") if "up" in frame else up
    try:
        return look_at(position, target, frame_up)
    except ValueError as exc:
        raise NgpError(f"{where}: {exc}") from exc


def load_camera_path(path: Path, rig: CameraRig, frames: int | None = None, width: int | None = None,
                     height: int | None = None, res: int | None = None, fps: float | None = None,
                     even: bool = False) -> tuple[Cameras, float]:
    """Read a camera-path JSON (module docstring) into (cameras in the method's frame, fps).
    Arguments given here override the file's size / fps; `frames` resamples the path."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise NgpError(f"{path}: camera path file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise NgpError(f"{path}: malformed JSON ({exc})") from exc
    if is_nerfstudio_path(data):  # nerfstudio's camera_path.json: every frame listed
        data = from_nerfstudio(data, path)
    if not isinstance(data, dict):
        raise NgpError(f"{path}: expected a JSON object with 'frames'")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise NgpError(f"{path}: unknown key '{unknown[0]}' (allowed: {', '.join(sorted(_TOP_KEYS))})")
    keyframes = data.get("frames")
    if not isinstance(keyframes, list) or not keyframes:
        raise NgpError(f"{path}: 'frames' must be a non-empty list")
    file_fps = _number(data["fps"], f"{path}: fps") if "fps" in data else DEFAULT_FPS
    fps = float(fps) if fps is not None else file_fps
    if fps <= 0:
        raise NgpError(f"--fps must be positive, got {fps}")
    size = {}
    for key in ("width", "height"):
        if key in data:
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise NgpError(f"{path}: {key} must be a positive integer, got {json.dumps(v)[:40]}")
            size[key] = v
    if width is None and height is None and res is None and size:
        if len(size) != 2:
            raise NgpError(f"{path}: give both width and height")
        width, height = size["width"], size["height"]
    w, h = output_size(rig, width, height, res, even)
    default_fov = rig.reference_fov_y()
    if "fov_deg" in data:
        default_fov = _number(data["fov_deg"], f"{path}: fov_deg")
    up = _vector(data["up"], 3, f"{path}: up") if "up" in data else rig.world_up()

    poses, fovs, times = [], [], []
    for k, frame in enumerate(keyframes):
        where = f"{path}: frames[{k}]"
        if not isinstance(frame, dict):
            raise NgpError(f"{where}: expected an object")
        unknown = sorted(set(frame) - _FRAME_KEYS)
        if unknown:
            raise NgpError(f"{where}: unknown key '{unknown[0]}' (allowed: {', '.join(sorted(_FRAME_KEYS))})")
        poses.append(_frame_pose(frame, where, up))
        fov = _number(frame["fov_deg"], f"{where}.fov_deg") if "fov_deg" in frame else default_fov
        if not fov < 180.0:
            raise NgpError(f"{where}.fov_deg: must be below 180 degrees, got {fov}")
        fovs.append(fov)
        if "time" in frame:
            times.append(_number(frame["time"], f"{where}.time", positive=False))
    if times and len(times) != len(keyframes):
        missing = next(k for k, f in enumerate(keyframes) if "time" not in f)
        raise NgpError(f"{path}: frames[{missing}]: 'time' is given on some frames but not this one")
    poses_w, fovs = np.stack(poses), np.asarray(fovs)
    if frames is not None:
        check_frames(frames)
    if times:
        t = np.asarray(times)
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if len(bad):
            raise NgpError(f"{path}: frames[{bad[0] + 1}].time: times must increase strictly")
        count = frames if frames is not None else round((t[-1] - t[0]) * fps) + 1
        where = f"{path}" if frames is not None else f"{path}: {t[-1] - t[0]:g} s of keyframes at fps {fps:g}"
        check_path_size(count, w, h, even, where)  # before anything is sampled
        query = np.linspace(t[0], t[-1], frames) if frames is not None else t[0] + np.arange(count) / fps
    else:
        t = np.arange(len(keyframes), dtype=np.float64)
        check_path_size(len(keyframes) if frames is None else frames, w, h, even, f"{path}")
        query = t if frames is None else np.linspace(0.0, t[-1], frames)
    poses_w = interpolate_poses(t, poses_w, query)
    fov = np.clip(catmull_rom(t, fovs, query), 1e-3, 179.0)
    fy = 0.5 * h / np.tan(np.radians(fov) / 2.0)
    to_method = rig.normalization.apply_to_c2w(torch.as_tensor(poses_w, dtype=torch.float64)).numpy()
    return pinhole_cameras(to_method, w, h, fy, fy), fps


def save_camera_path(path: Path, cameras: Cameras, rig: CameraRig, fps: float = DEFAULT_FPS) -> None:
    """Write `cameras` (method frame) as a camera-path JSON in the dataset's frame, one keyframe
    per camera at time k / fps, so `load_camera_path` gives the same cameras back."""
    from ngpkit.runio import write_json

    world = rig.normalization.c2w_to_world(cameras.c2w.double().numpy())
    height = int(cameras.height[0])
    frames = []
    for k in range(len(cameras)):
        fov = 2.0 * math.degrees(math.atan(0.5 * height / float(cameras.fy[k])))
        frames.append({"c2w": [[float(v) for v in row] for row in world[k]], "fov_deg": fov, "time": k / fps})
    write_json(Path(path), {"fps": fps, "width": int(cameras.width[0]), "height": height, "frames": frames})


