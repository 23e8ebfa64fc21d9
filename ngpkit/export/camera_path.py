"""Camera paths for novel-view videos: orbit, spiral, spline through training views, JSON file.

Every path function is pure: it reads a `Scene` (in the method's frame, as `open_run` returns
it) and returns a `Cameras` batch in that same frame (pinhole, OpenGL axes: x right, y up, the
camera looks along -z). Intrinsics keep the training cameras' horizontal field of view at the
requested size. `path_bounds` gives each path camera a near/far.

- orbit: a circle around the scene centre (AABB centre for object scenes with a white
  background, else the least-squares point closest to the training cameras' optical axes), at
  the training cameras' mean distance and mean elevation, about their mean up vector.
- spiral: the LLFF / NeRF forward-facing render path: around the average training pose, radii
  from the 90th percentile of the camera positions in that pose's frame, two turns, looking
  at a focus depth 1 / ((1 - 0.75) / (0.9 near) + 0.75 / (5 far)).
- interp: a Catmull-Rom spline on the positions of chosen training cameras and a cubic
  rotation spline (scipy's RotationSpline) on their orientations; it passes through every key.
- file: a JSON camera path (format below) with keyframe interpolation by time.

Camera-path JSON (coordinates in the dataset's own world frame, i.e. those of its
transforms.json / poses files; `load_camera_path` maps them into the method's frame with the
scene's Normalization):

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

from ngpkit.data.scene import Cameras, Normalization, Scene
from ngpkit.errors import NgpError

PATH_KINDS = ("orbit", "spiral", "interp", "file")
DEFAULT_FPS = 30.0
_MAX_ELEVATION = math.radians(80.0)  # keep orbits away from the up axis, where look-at degenerates
_TOP_KEYS = {"fps", "width", "height", "up", "fov_deg", "frames"}
_FRAME_KEYS = {"position", "look_at", "up", "rotation", "c2w", "fov_deg", "time"}


# --- small geometry helpers -------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def look_at(eye, target, up) -> np.ndarray:
    """OpenGL camera-to-world (4, 4) at `eye` looking at `target` with `up` roughly up.
    Raises ValueError when eye == target or the view direction is parallel to `up`."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    if np.linalg.norm(back) < 1e-12:
        raise ValueError("position and look_at coincide")
    back = _unit(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up), 1e-30):
        raise ValueError("the view direction is parallel to the up vector")
    right = _unit(right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(back, right), back, eye
    return c2w


def train_c2w(scene: Scene) -> np.ndarray:
    """Camera-to-world (N, 4, 4) float64 of the training views."""
    idx = scene.splits.get("train", np.arange(len(scene)))
    return scene.cameras.c2w[torch.as_tensor(idx, dtype=torch.long)].double().numpy()


def mean_up(scene: Scene) -> np.ndarray:
    """Unit mean of the training cameras' up (y) axes."""
    up = train_c2w(scene)[:, :3, 1].sum(0)
    if np.linalg.norm(up) < 1e-9:
        raise NgpError("the training cameras' up vectors cancel out; cannot choose an up direction")
    return _unit(up)


def scene_center(scene: Scene) -> np.ndarray:
    """The point the training cameras look at: the AABB centre for object scenes (white
    background), else the least-squares point closest to their optical axes; when those axes
    are nearly parallel (forward-facing captures), the point at the focus depth in front of
    the mean camera."""
    if scene.white_background:
        return (scene.aabb[0].astype(np.float64) + scene.aabb[1].astype(np.float64)) / 2.0
    c2w = train_c2w(scene)
    origins, axes = c2w[:, :3, 3], -c2w[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # I - d d^T per camera
    a = proj.sum(0)
    b = (proj @ origins[:, :, None]).sum(0)[:, 0]
    if np.linalg.eigvalsh(a / len(c2w)).min() > 0.02:
        return np.linalg.solve(a, b)
    forward = _unit(axes.sum(0))
    return origins.mean(0) + forward * focus_depth(scene)


def focus_depth(scene: Scene) -> float:
    """LLFF's focus distance: harmonic blend of 0.9 x the nearest and 5 x the farthest bound."""
    idx = scene.splits.get("train", np.arange(len(scene)))
    close, inf = float(np.min(scene.near[idx])) * 0.9, float(np.max(scene.far[idx])) * 5.0
    dt = 0.75
    return 1.0 / ((1.0 - dt) / close + dt / inf)


def _reference(scene: Scene) -> int:
    return int(scene.splits.get("train", np.arange(len(scene)))[0])


def output_size(scene: Scene, width: int | None = None, height: int | None = None, res: int | None = None,
                even: bool = False) -> tuple[int, int]:
    """Frame size: explicit width/height; or `res` as the longer side at the training aspect; else
    the training resolution. `even` rounds up to even sizes (H.264 in yuv420p needs them)."""
    ref = _reference(scene)
    w0, h0 = int(scene.cameras.width[ref]), int(scene.cameras.height[ref])
    if res is not None:
        if res < 1:
            raise NgpError(f"--res must be positive, got {res}")
        s = res / max(w0, h0)
        w, h = max(1, round(w0 * s)), max(1, round(h0 * s))
    else:
        w, h = w0, h0
    if width is not None or height is not None:
        if width is None or height is None:
            raise NgpError("give both --width and --height (or --res)")
        w, h = int(width), int(height)
    if w < 1 or h < 1:
        raise NgpError(f"frame size must be positive, got {w}x{h}")
    if even:
        w, h = w + w % 2, h + h % 2
    return w, h


def pinhole_cameras(c2w: np.ndarray, width: int, height: int, fx, fy) -> Cameras:
    """A pinhole batch with the principal point at the image centre."""
    return Cameras.create(c2w, fx, fy, width / 2.0, height / 2.0, width, height)


def _focals(scene: Scene, width: int, height: int) -> tuple[float, float]:
    """Focal lengths at `width` x `height` that keep the training cameras' horizontal field of view
    and pixel aspect."""
    ref = _reference(scene)
    cams = scene.cameras
    fx = float(cams.fx[ref]) * width / float(cams.width[ref])
    return fx, fx * float(cams.fy[ref]) / float(cams.fx[ref])


def _check_frames(frames: int) -> None:
    if frames < 1:
        raise NgpError(f"--frames must be at least 1, got {frames}")


# --- paths ------------------------------------------------------------------------------------


def orbit_path(scene: Scene, frames: int, width: int, height: int, turns: float = 1.0) -> Cameras:
    """`frames` cameras on a circle around `scene_center` at the training cameras' mean distance and
    elevation (about their mean up vector), all looking at the centre; starts near the first
    training camera and turns counter-clockwise about up."""
    _check_frames(frames)
    center, up = scene_center(scene), mean_up(scene)
    offsets = train_c2w(scene)[:, :3, 3] - center
    dist = np.linalg.norm(offsets, axis=1)
    radius = float(dist.mean())
    elevation = float(np.clip(np.arcsin(np.clip(offsets @ up / dist, -1, 1)).mean(), -_MAX_ELEVATION, _MAX_ELEVATION))
    e1 = offsets[0] - (offsets[0] @ up) * up
    if np.linalg.norm(e1) < 1e-6 * radius:
        e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 = _unit(e1)
    e2 = np.cross(up, e1)
    poses = []
    for k in range(frames):
        theta = 2.0 * math.pi * turns * k / frames
        ring = math.cos(theta) * e1 + math.sin(theta) * e2
        eye = center + radius * (math.cos(elevation) * ring + math.sin(elevation) * up)
        poses.append(look_at(eye, center, up))
    fx, fy = _focals(scene, width, height)
    return pinhole_cameras(np.stack(poses), width, height, fx, fy)


def spiral_path(scene: Scene, frames: int, width: int, height: int, rots: float = 2.0, zrate: float = 0.5,
                percentile: float = 90.0) -> Cameras:
    """The forward-facing spiral of LLFF / NeRF: around the average training pose, radii from the
    `percentile` of |camera position| in that pose's frame, looking at the focus depth."""
    _check_frames(frames)
    c2w = train_c2w(scene)
    back = c2w[:, :3, 2].sum(0)
    if np.linalg.norm(back) < 0.9 * len(c2w):
        raise NgpError("--path spiral is for forward-facing captures; these cameras look in many "
                       "directions (use --path orbit)")
    from ngpkit.data.normalize import average_pose

    avg = average_pose(torch.as_tensor(c2w))
    rot, centre = avg[:3, :3], avg[:3, 3]
    local = (c2w[:, :3, 3] - centre) @ rot  # positions in the average pose's axes
    rads = np.percentile(np.abs(local), percentile, axis=0)
    up = _unit(c2w[:, :3, 1].sum(0))
    target = centre + rot @ np.array([0.0, 0.0, -focus_depth(scene)])
    poses = []
    for theta in np.linspace(0.0, 2.0 * math.pi * rots, frames + 1)[:-1]:
        offset = np.array([math.cos(theta), -math.sin(theta), -math.sin(theta * zrate)]) * rads
        poses.append(look_at(centre + rot @ offset, target, up))
    fx, fy = _focals(scene, width, height)
    return pinhole_cameras(np.stack(poses), width, height, fx, fy)


def catmull_rom(times: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation with Catmull-Rom tangents m_i = (v_{i+1} - v_{i-1}) /
    (t_{i+1} - t_{i-1}) (one-sided at the ends) over strictly increasing `times` [K];
    `values` [K, ...]; passes through every key; constant for K = 1."""
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    query = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        return np.repeat(values[:1], len(query), axis=0)
    tangents = np.empty_like(values)
    tangents[1:-1] = (values[2:] - values[:-2]) / (times[2:] - times[:-2]).reshape(-1, *[1] * (values.ndim - 1))
    tangents[0] = (values[1] - values[0]) / (times[1] - times[0])
    tangents[-1] = (values[-1] - values[-2]) / (times[-1] - times[-2])
    seg = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    h = times[seg + 1] - times[seg]
    s = ((query - times[seg]) / h).reshape(-1, *[1] * (values.ndim - 1))
    hh = h.reshape(s.shape)
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * values[seg] + h10 * hh * tangents[seg] + h01 * values[seg + 1] + h11 * hh * tangents[seg + 1]


def interpolate_poses(times: np.ndarray, c2w: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Camera-to-world (Q, 4, 4) at `query` times through key poses c2w [K, 4, 4] at `times`:
    Catmull-Rom on positions, scipy's cubic RotationSpline on orientations."""
    from scipy.spatial.transform import Rotation, RotationSpline

    out = np.tile(np.eye(4), (len(query), 1, 1))
    out[:, :3, 3] = catmull_rom(times, c2w[:, :3, 3], query)
    if len(times) == 1:
        out[:, :3, :3] = c2w[0, :3, :3]
    else:
        spline = RotationSpline(times, Rotation.from_matrix(c2w[:, :3, :3]))
        out[:, :3, :3] = spline(np.clip(query, times[0], times[-1])).as_matrix()
    return out


def default_interp_views(scene: Scene, count: int = 6) -> list[int]:
    """Up to `count` training views (positions in the training split), spread evenly by azimuth
    about the mean up vector and ordered by it, so the spline sweeps once around the scene."""
    c2w = train_c2w(scene)
    n = len(c2w)
    if n <= count:
        picks = list(range(n))
    else:
        picks = [int(i) for i in np.linspace(0, n - 1, count).round()]
    center, up = scene_center(scene), mean_up(scene)
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 = _unit(e1)
    e2 = np.cross(up, e1)
    off = c2w[picks, :3, 3] - center
    azimuth = np.arctan2(off @ e2, off @ e1)
    return [picks[i] for i in np.argsort(azimuth)]


def interp_path(scene: Scene, frames: int, width: int, height: int, views: list[int] | None = None) -> Cameras:
    """A smooth path through training cameras `views` (positions in the training split, in the
    order given; default `default_interp_views`). Frame 0 is the first key and the last frame is
    the last key; with frames = (K - 1) m + 1 every m-th frame is exactly a key camera."""
    _check_frames(frames)
    c2w = train_c2w(scene)
    views = default_interp_views(scene) if views is None else list(views)
    if len(views) < 2:
        raise NgpError("--path interp needs at least two --views")
    for v in views:
        if not 0 <= v < len(c2w):
            raise NgpError(f"--views: training view {v} out of range (0..{len(c2w) - 1})")
    times = np.arange(len(views), dtype=np.float64)
    query = np.linspace(0.0, len(views) - 1.0, frames) if frames > 1 else np.zeros(1)
    poses = interpolate_poses(times, c2w[views], query)
    fx, fy = _focals(scene, width, height)
    return pinhole_cameras(poses, width, height, fx, fy)


def path_bounds(scene: Scene, cameras: Cameras) -> tuple[np.ndarray, np.ndarray]:
    """Near/far per path camera: the training views' mean bounds, shifted by how much nearer to (or
    farther from) the scene centre the camera is than the training cameras on average (an orbit
    at the training distance keeps them exactly). Forward-facing scenes keep the training bounds."""
    idx = scene.splits.get("train", np.arange(len(scene)))
    near, far = float(np.mean(scene.near[idx])), float(np.mean(scene.far[idx]))
    n = len(cameras)
    if scene.forward_facing:
        return np.full(n, near), np.full(n, far)
    center = scene_center(scene)
    train_dist = float(np.linalg.norm(train_c2w(scene)[:, :3, 3] - center, axis=1).mean())
    shift = np.linalg.norm(cameras.c2w[:, :3, 3].double().numpy() - center, axis=1) - train_dist
    return np.maximum(near + shift, 1e-3 * near), np.maximum(far + shift, near * 1e-3 + 1e-6)


# --- camera-path files ------------------------------------------------------------------------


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


def _world_up(scene: Scene) -> np.ndarray:
    """The training cameras' mean up vector in the dataset's world frame."""
    rot = np.asarray(scene.normalization.rotation, dtype=np.float64)
    return _unit(rot.T @ mean_up(scene))


def _to_world(norm: Normalization, c2w: np.ndarray) -> np.ndarray:
    """Inverse of Normalization.apply_to_c2w: scene-frame poses back to the dataset's frame."""
    rot = np.asarray(norm.rotation, dtype=np.float64)
    out = np.array(c2w, dtype=np.float64)
    out[..., :3, :3] = rot.T @ out[..., :3, :3]
    out[..., :3, 3] = ((out[..., :3, 3] - np.asarray(norm.offset)) / norm.scale) @ rot  # R^T (x - t) / s
    return out


def _to_scene(norm: Normalization, c2w: np.ndarray) -> np.ndarray:
    return norm.apply_to_c2w(torch.as_tensor(c2w, dtype=torch.float64)).numpy()


def load_camera_path(path: Path, scene: Scene, frames: int | None = None, width: int | None = None,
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
    w, h = output_size(scene, width, height, res, even)
    ref = _reference(scene)
    default_fov = 2.0 * math.degrees(math.atan(0.5 * float(scene.cameras.height[ref]) / float(scene.cameras.fy[ref])))
    if "fov_deg" in data:
        default_fov = _number(data["fov_deg"], f"{path}: fov_deg")
    up = _vector(data["up"], 3, f"{path}: up") if "up" in data else _world_up(scene)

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
    if times:
        t = np.asarray(times)
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if len(bad):
            raise NgpError(f"{path}: frames[{bad[0] + 1}].time: times must increase strictly")
        if frames is not None:
            _check_frames(frames)
            query = np.linspace(t[0], t[-1], frames)
        else:
            query = t[0] + np.arange(int(round((t[-1] - t[0]) * fps)) + 1) / fps
    else:
        t = np.arange(len(keyframes), dtype=np.float64)
        if frames is None:
            query = t
        else:
            _check_frames(frames)
            query = np.linspace(0.0, t[-1], frames)
    poses_w = interpolate_poses(t, poses_w, query)
    fov = np.clip(catmull_rom(t, fovs, query), 1e-3, 179.0)
    fy = 0.5 * h / np.tan(np.radians(fov) / 2.0)
    return pinhole_cameras(_to_scene(scene.normalization, poses_w), w, h, fy, fy), fps


def save_camera_path(path: Path, cameras: Cameras, scene: Scene, fps: float = DEFAULT_FPS) -> None:
    """Write `cameras` (method frame) as a camera-path JSON in the dataset's frame, one keyframe
    per camera at time k / fps, so `load_camera_path` gives the same cameras back."""
    from ngpkit.runio import write_json

    world = _to_world(scene.normalization, cameras.c2w.double().numpy())
    height = int(cameras.height[0])
    frames = []
    for k in range(len(cameras)):
        fov = 2.0 * math.degrees(math.atan(0.5 * height / float(cameras.fy[k])))
        frames.append({"c2w": [[float(v) for v in row] for row in world[k]], "fov_deg": fov, "time": k / fps})
    write_json(Path(path), {"fps": fps, "width": int(cameras.width[0]), "height": height, "frames": frames})


def make_path(kind: str, scene: Scene, frames: int | None = None, width: int | None = None,
              height: int | None = None, res: int | None = None, views: list[int] | None = None,
              camera_path: Path | None = None, fps: float | None = None,
              even: bool = False) -> tuple[Cameras, float]:
    """Dispatch on `kind` (one of PATH_KINDS): (cameras in the method's frame, fps)."""
    if kind not in PATH_KINDS:
        raise NgpError(f"unknown camera path '{kind}' (choose from {', '.join(PATH_KINDS)})")
    if kind == "file":
        if camera_path is None:
            raise NgpError("--path file needs --camera-path FILE.json")
        return load_camera_path(camera_path, scene, frames, width, height, res, fps, even)
    w, h = output_size(scene, width, height, res, even)
    fps = DEFAULT_FPS if fps is None else float(fps)
    if fps <= 0:
        raise NgpError(f"--fps must be positive, got {fps}")
    n = 120 if frames is None else frames
    if kind == "orbit":
        return orbit_path(scene, n, w, h), fps
    if kind == "spiral":
        return spiral_path(scene, n, w, h), fps
    return interp_path(scene, n, w, h, views), fps
