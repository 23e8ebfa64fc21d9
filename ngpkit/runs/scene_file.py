"""RUN/scene.json: the scene a radiance run was trained on, without its images.

Rendering, exporting and viewing need the cameras (poses, intrinsics, lens model, image sizes),
view names and splits, near/far, and what the scene is (kind, background, aabb, extent, the
dataset-to-scene normalisation), not the pixels; so a run keeps them and reopens from them after
its dataset moved or on another machine. Values are stored as JSON numbers that read back to the
same float32 values, so a render from scene.json equals one from the dataset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ngpkit.cameras import Cameras, Normalization
from ngpkit.data.scene import Scene
from ngpkit.errors import RunError
from ngpkit.runio import read_json, write_json

SCENE = "scene.json"
SCENE_FORMAT = 1
_CAMERA_FIELDS = ("c2w", "fx", "fy", "cx", "cy", "width", "height", "model", "dist")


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
    `where` and the field when something is missing or malformed."""
    if not isinstance(d, dict) or d.get("format") != SCENE_FORMAT:
        raise RunError(f"{where}: not a scene file of this ngpkit version (format "
                       f"{d.get('format') if isinstance(d, dict) else '?'}, expected {SCENE_FORMAT})")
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
