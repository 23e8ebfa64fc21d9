"""Procedural camera paths for novel-view videos: orbit, spiral, spline through training views.

Every path function is pure: it reads a `CameraRig` (the training cameras in the method's frame)
and returns a pinhole `Cameras` batch in that same frame (OpenGL axes). Intrinsics keep the
training cameras' horizontal field of view at the requested size. `path_bounds` gives each path
camera a near/far. Camera-path files (the `file` kind) are read by `ngpkit.cameras.path_file`.

- orbit: a circle around the rig's centre at the training cameras' mean distance and mean
  elevation, about their mean up vector (`OrbitBasis`, azimuth 0 at the first training view).
- spiral: the LLFF / NeRF forward-facing render path: around the average training pose, radii
  from the 90th percentile of the camera positions in that pose's frame, two turns, looking
  at a focus depth 1 / ((1 - 0.75) / (0.9 near) + 0.75 / (5 far)).
- interp: a Catmull-Rom spline on the positions of chosen training cameras and a cubic
  rotation spline (scipy's RotationSpline) on their orientations; it passes through every key.

Sizes are checked before any pose is sampled (`check_path_size`): H.264 frames at most 16384
pixels a side, and the poses plus one frame's buffers within the memory available.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ngpkit.cameras.poses import average_pose, focus_depth, unit
from ngpkit.cameras.rig import CameraRig
from ngpkit.cameras.types import Cameras
from ngpkit.errors import NgpError
from ngpkit.memory import Need, check_needs

PATH_KINDS = ("orbit", "spiral", "interp", "file")
DEFAULT_FPS = 30.0
DEFAULT_FRAMES = 120
MAX_ELEVATION_DEG = 80.0  # keep orbits away from the up axis, where look-at degenerates
H264_MAX_SIDE = 16384  # libx264 refuses larger frames (and ffmpeg then writes an empty file)
PATH_FRAME_BYTES = 1024  # a path frame while sampling: its float64 4x4 poses (several copies) and Cameras
PIXEL_BYTES = 64  # a rendered pixel: its coordinates, rgb / depth / opacity chunks, their concatenation, uint8


def check_path_size(frames: float, width: int, height: int, video: bool, where: str = "camera path",
                    available: int | None = None) -> None:
    """Refuse, before any pose is sampled, a path that cannot be rendered: H.264 frames above
    `H264_MAX_SIDE` a side, or poses plus one frame's buffers above the memory available."""
    if video and (width > H264_MAX_SIDE or height > H264_MAX_SIDE):
        raise NgpError(f"{where}: {width}x{height} frames exceed H.264's {H264_MAX_SIDE} pixels a side; lower "
                       "the width / height (--width, --height, --res) or write PNG frames (--out DIR)")
    needs = [Need("camera-path poses", float(frames) * PATH_FRAME_BYTES, f"{float(frames):,.0f} frames"),
             Need("one frame's buffers", float(width) * float(height) * PIXEL_BYTES, f"{width}x{height}")]
    check_needs(needs, where, "cpu", available, "lower the frame count (fps, --frames, the keyframes' times) "
                "or the frame size")


def output_size(rig: CameraRig, width: int | None = None, height: int | None = None, res: int | None = None,
                even: bool = False) -> tuple[int, int]:
    """Frame size: explicit width/height; or `res` as the longer side at the training aspect; else
    the training resolution. `even` rounds up to even sizes (H.264 in yuv420p needs them)."""
    w0, h0 = rig.reference_size()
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


def check_frames(frames: int) -> None:
    if frames < 1:
        raise NgpError(f"--frames must be at least 1, got {frames}")


def orbit_path(rig: CameraRig, frames: int, width: int, height: int, turns: float = 1.0) -> Cameras:
    """`frames` cameras on a circle around the rig's centre at the training cameras' mean distance
    and elevation (about their mean up vector), all looking at the centre; starts at the first
    training camera's azimuth and turns counter-clockwise about up."""
    check_frames(frames)
    basis = rig.orbit()
    spherical = [basis.spherical(p) for p in rig.c2w()[:, :3, 3]]
    radius = float(np.mean([r for _, _, r in spherical]))
    elevation = float(np.clip(np.mean([e for _, e, _ in spherical]), -MAX_ELEVATION_DEG, MAX_ELEVATION_DEG))
    poses = [basis.pose(360.0 * turns * k / frames, elevation, radius) for k in range(frames)]
    fx, fy = rig.focals(width, height)
    return pinhole_cameras(np.stack(poses), width, height, fx, fy)


def spiral_path(rig: CameraRig, frames: int, width: int, height: int, rots: float = 2.0, zrate: float = 0.5,
                percentile: float = 90.0) -> Cameras:
    """The forward-facing spiral of LLFF / NeRF: around the average training pose, radii from the
    `percentile` of |camera position| in that pose's frame, looking at the focus depth."""
    from ngpkit.cameras.poses import look_at

    check_frames(frames)
    c2w = rig.c2w()
    if np.linalg.norm(c2w[:, :3, 2].sum(0)) < 0.9 * len(c2w):
        raise NgpError("--path spiral is for forward-facing captures; these cameras look in many "
                       "directions (use --path orbit)")
    avg = average_pose(c2w)
    rot, centre = avg[:3, :3], avg[:3, 3]
    local = (c2w[:, :3, 3] - centre) @ rot  # positions in the average pose's axes
    rads = np.percentile(np.abs(local), percentile, axis=0)
    up = unit(c2w[:, :3, 1].sum(0))
    target = centre + rot @ np.array([0.0, 0.0, -focus_depth(rig.near, rig.far)])
    poses = []
    for theta in np.linspace(0.0, 2.0 * math.pi * rots, frames + 1)[:-1]:
        offset = np.array([math.cos(theta), -math.sin(theta), -math.sin(theta * zrate)]) * rads
        poses.append(look_at(centre + rot @ offset, target, up))
    fx, fy = rig.focals(width, height)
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


def default_interp_views(rig: CameraRig, count: int = 6) -> list[int]:
    """Up to `count` training views (positions in the training split), spread evenly by azimuth
    about the mean up vector and ordered by it, so the spline sweeps once around the scene."""
    c2w = rig.c2w()
    n = len(c2w)
    picks = list(range(n)) if n <= count else [int(i) for i in np.linspace(0, n - 1, count).round()]
    basis = rig.orbit()
    azimuth = [basis.spherical(c2w[i, :3, 3])[0] for i in picks]
    return [picks[i] for i in np.argsort(azimuth)]


def interp_path(rig: CameraRig, frames: int, width: int, height: int, views: list[int] | None = None) -> Cameras:
    """A smooth path through training cameras `views` (positions in the training split, in the
    order given; default `default_interp_views`). Frame 0 is the first key and the last frame is
    the last key; with frames = (K - 1) m + 1 every m-th frame is exactly a key camera."""
    check_frames(frames)
    c2w = rig.c2w()
    views = default_interp_views(rig) if views is None else list(views)
    if len(views) < 2:
        raise NgpError("--path interp needs at least two --views")
    for v in views:
        if not 0 <= v < len(c2w):
            raise NgpError(f"--views: training view {v} out of range (0..{len(c2w) - 1})")
    times = np.arange(len(views), dtype=np.float64)
    query = np.linspace(0.0, len(views) - 1.0, frames) if frames > 1 else np.zeros(1)
    poses = interpolate_poses(times, c2w[views], query)
    fx, fy = rig.focals(width, height)
    return pinhole_cameras(poses, width, height, fx, fy)


def path_bounds(rig: CameraRig, cameras: Cameras) -> tuple[np.ndarray, np.ndarray]:
    """Near/far per path camera: the training views' mean bounds, shifted by how much nearer to (or
    farther from) the scene centre the camera is than the training cameras on average (an orbit
    at the training distance keeps them exactly). Forward-facing scenes keep the training bounds."""
    near, far = float(np.mean(rig.near)), float(np.mean(rig.far))
    n = len(cameras)
    if rig.forward_facing:
        return np.full(n, near), np.full(n, far)
    train_dist = float(np.linalg.norm(rig.c2w()[:, :3, 3] - rig.center, axis=1).mean())
    shift = np.linalg.norm(cameras.c2w[:, :3, 3].double().numpy() - rig.center, axis=1) - train_dist
    return np.maximum(near + shift, 1e-3 * near), np.maximum(far + shift, near * 1e-3 + 1e-6)


def make_path(kind: str, rig: CameraRig, frames: int | None = None, width: int | None = None,
              height: int | None = None, res: int | None = None, views: list[int] | None = None,
              camera_path: Path | None = None, fps: float | None = None,
              even: bool = False) -> tuple[Cameras, float]:
    """Dispatch on `kind` (one of PATH_KINDS): (cameras in the method's frame, fps)."""
    if kind not in PATH_KINDS:
        raise NgpError(f"unknown camera path '{kind}' (choose from {', '.join(PATH_KINDS)})")
    if kind == "file":
        from ngpkit.cameras.path_file import load_camera_path

        if camera_path is None:
            raise NgpError("--path file needs --camera-path FILE.json")
        return load_camera_path(camera_path, rig, frames, width, height, res, fps, even)
    w, h = output_size(rig, width, height, res, even)
    fps = DEFAULT_FPS if fps is None else float(fps)
    if fps <= 0:
        raise NgpError(f"--fps must be positive, got {fps}")
    n = DEFAULT_FRAMES if frames is None else frames
    check_frames(n)
    check_path_size(n, w, h, even, f"--path {kind}")
    if kind == "orbit":
        return orbit_path(rig, n, w, h), fps
    if kind == "spiral":
        return spiral_path(rig, n, w, h), fps
    return interp_path(rig, n, w, h, views), fps
