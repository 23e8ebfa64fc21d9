"""nerfstudio's camera paths (`camera_path.json`, written by its viewer's render panel and read by
`ns-render camera-path`), read as ngpkit camera-path JSON (`ngpkit.cameras.path_file`).

nerfstudio writes every frame of the video, already sampled at its fps:

    {"camera_type": "perspective", "render_width": 1920, "render_height": 1080, "fps": 24,
     "seconds": 4, "camera_path": [{"camera_to_world": [16 numbers, row-major 4x4, OpenGL axes],
                                    "fov": 50 (vertical, degrees), "aspect": 1.78}, ...],
     "keyframes": [...], "smoothness_value": 0.5, "is_cycle": false, "crop": null, ...}

Its poses are in nerfstudio's scene frame: the dataset's frame after its data parser's
transform and scale (nerfstudio saves them as `dataparser_transforms.json` in its output folder).
With that file beside the camera path, the map is undone, so that the path lands in the
dataset's own frame, which ngpkit's paths are given in; without it the poses are taken to be in
the dataset's frame already (a data parser run with `--orientation-method none
--center-method none --auto-scale-poses False`, or a path written for ngpkit).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ngpkit.errors import NgpError

DATAPARSER_TRANSFORMS = "dataparser_transforms.json"
# keys nerfstudio's viewer writes that only its own editor reads (keyframes, smoothing, the crop box)
_EDITOR_KEYS = {"keyframes", "smoothness_value", "is_cycle", "crop", "seconds", "default_fov",
                "default_transition_sec", "version", "render_time"}
_KEYS = {"camera_type", "render_width", "render_height", "fps", "camera_path"} | _EDITOR_KEYS
_FRAME_KEYS = {"camera_to_world", "fov", "aspect", "render_time"}


def is_nerfstudio_path(data: object) -> bool:
    return isinstance(data, dict) and "camera_path" in data


def _scene_to_dataset(path: Path) -> np.ndarray | None:
    """The 4x4 map from nerfstudio's scene frame back to the dataset's (None: no
    dataparser_transforms.json beside the camera path)."""
    file = path.parent / DATAPARSER_TRANSFORMS
    if not file.is_file():
        return None
    try:
        data = json.loads(file.read_text())
        transform = np.asarray(data["transform"], dtype=np.float64)
        scale = float(data["scale"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as exc:
        raise NgpError(f"{file}: expected 'transform' (3x4) and 'scale' from nerfstudio ({exc})") from None
    if transform.shape != (3, 4) or not np.isfinite(transform).all() or not (np.isfinite(scale) and scale > 0):
        raise NgpError(f"{file}: 'transform' must be a finite 3x4 matrix and 'scale' a positive number")
    forward = np.diag([scale, scale, scale, 1.0]) @ np.vstack([transform, [0.0, 0.0, 0.0, 1.0]])
    return np.linalg.inv(forward)


def from_nerfstudio(data: dict, path: Path) -> dict:
    """`data` (a nerfstudio camera_path.json) as ngpkit camera-path JSON in the dataset's frame:
    one frame per nerfstudio frame (c2w, vertical fov), its fps and render size."""
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise NgpError(f"{path}: unknown key '{unknown[0]}' for a nerfstudio camera path "
                       f"(read: {', '.join(sorted(_KEYS - _EDITOR_KEYS))})")
    kind = data.get("camera_type", "perspective")
    if kind != "perspective":
        raise NgpError(f"{path}: camera_type '{kind}': only perspective nerfstudio paths are rendered "
                       "(fisheye and equirectangular are not)")
    frames = data["camera_path"]
    if not isinstance(frames, list) or not frames:
        raise NgpError(f"{path}: 'camera_path' must be a non-empty list")
    to_dataset = _scene_to_dataset(path)
    out: dict = {"frames": []}
    for key, ours in (("render_width", "width"), ("render_height", "height"), ("fps", "fps")):
        if key in data:
            out[ours] = data[key]
    for k, frame in enumerate(frames):
        where = f"{path}: camera_path[{k}]"
        if not isinstance(frame, dict):
            raise NgpError(f"{where}: expected an object")
        unknown = sorted(set(frame) - _FRAME_KEYS)
        if unknown:
            raise NgpError(f"{where}: unknown key '{unknown[0]}' (read: camera_to_world, fov)")
        try:
            c2w = np.asarray(frame["camera_to_world"], dtype=np.float64).reshape(4, 4)
        except KeyError:
            raise NgpError(f"{where}: missing 'camera_to_world'") from None
        except (TypeError, ValueError):
            raise NgpError(f"{where}.camera_to_world: expected 16 numbers (a row-major 4x4 matrix)") from None
        if to_dataset is not None:
            c2w = to_dataset @ c2w
            c2w[:3, :3] /= np.linalg.norm(c2w[:3, :3], axis=0, keepdims=True)  # the scale undone on the axes too
        entry = {"c2w": c2w.tolist()}
        if "fov" in frame:
            entry["fov_deg"] = frame["fov"]
        out["frames"].append(entry)
    return out
