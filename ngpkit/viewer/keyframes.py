"""The camera-path editor's model: keyframes (method frame) and the camera-path JSON they become.

The file is the format `ngp render RUN --path file --camera-path FILE` reads
(`ngpkit.cameras.path_file`): poses as `c2w` in the dataset's frame (the rig's Normalization
undone), a vertical `fov_deg` and a `time` per keyframe, plus `fps`, `width` and `height`. Render
samples it every 1 / fps seconds with the same splines the editor's preview draws
(`ngpkit.cameras.paths.interpolate_poses`). Files go to RUN/camera_paths/NAME.json only: a client
names the file, never its folder.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ngpkit.cameras import CameraRig
from ngpkit.cameras.paths import catmull_rom, interpolate_poses
from ngpkit.viewer.camera import ViewError

PATHS_DIR = "camera_paths"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
MAX_KEYFRAMES = 500
MAX_OUTPUT_SIDE = 4096  # width / height of the video the path is rendered to
MAX_FPS = 240


@dataclass
class Keyframe:
    c2w: np.ndarray  # (4, 4) float64, method frame, OpenGL axes
    fov_y_deg: float


@dataclass
class KeyframePath:
    """Keyframes `seconds` apart, in the order they were added."""

    keyframes: list[Keyframe] = field(default_factory=list)
    seconds: float = 2.0  # between consecutive keyframes

    def add(self, c2w: np.ndarray, fov_y_deg: float) -> None:
        if len(self.keyframes) >= MAX_KEYFRAMES:
            raise ViewError(f"a camera path holds at most {MAX_KEYFRAMES} keyframes")
        self.keyframes.append(Keyframe(np.array(c2w, dtype=np.float64), float(fov_y_deg)))

    def times(self) -> np.ndarray:
        return np.arange(len(self.keyframes), dtype=np.float64) * self.seconds

    def duration(self) -> float:
        return max(len(self.keyframes) - 1, 0) * self.seconds

    def pose_at(self, t: float) -> tuple[np.ndarray, float]:
        """(c2w, vertical fov) at time t, interpolated as `ngp render` does."""
        poses, fov = self.sample(np.array([float(t)]))
        return poses[0], float(fov[0])

    def sample(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c2w (Q, 4, 4), fov (Q,)) at `query` times."""
        if not self.keyframes:
            raise ViewError("the camera path has no keyframes")
        t = self.times()
        poses = interpolate_poses(t, np.stack([k.c2w for k in self.keyframes]), query)
        fov = np.clip(catmull_rom(t, np.array([k.fov_y_deg for k in self.keyframes]), query), 1e-3, 179.0)
        return poses, fov

    def document(self, rig: CameraRig, fps: float, width: int, height: int) -> dict:
        """The camera-path JSON (dataset frame) of these keyframes."""
        check_output(fps, width, height)
        if not self.keyframes:
            raise ViewError("add at least one keyframe before saving")
        world = rig.normalization.c2w_to_world(np.stack([k.c2w for k in self.keyframes]))
        frames = [{"c2w": [[float(v) for v in row] for row in pose], "fov_deg": float(k.fov_y_deg), "time": float(t)}
                  for pose, k, t in zip(world, self.keyframes, self.times())]
        return {"fps": float(fps), "width": int(width), "height": int(height), "frames": frames}


def check_output(fps: float, width: int, height: int) -> None:
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise ViewError(f"fps must lie in (0, {MAX_FPS}]")
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or not 1 <= v <= MAX_OUTPUT_SIDE:
            raise ViewError(f"{name} must be a whole number of pixels in 1..{MAX_OUTPUT_SIDE}")


def path_file(run_dir: Path, name: str) -> Path:
    """RUN/camera_paths/NAME.json for a plain file name (letters, digits, '_', '-', '.'; no folders)."""
    stem = name.strip()
    if stem.lower().endswith(".json"):
        stem = stem[:-5]
    if not _NAME.fullmatch(stem) or ".." in stem:
        raise ViewError("the file name may hold letters, digits, '_', '-' and '.', up to 64 characters, no folders")
    return Path(run_dir) / PATHS_DIR / f"{stem}.json"


def save_path(run_dir: Path, name: str, path: KeyframePath, rig: CameraRig, fps: float, width: int,
              height: int) -> Path:
    """Write the camera-path JSON of `path` to RUN/camera_paths/NAME.json; returns the file."""
    from ngpkit.runio import write_json

    target = path_file(run_dir, name)
    document = path.document(rig, fps, width, height)
    target.parent.mkdir(parents=True, exist_ok=True)
    write_json(target, document)
    return target
