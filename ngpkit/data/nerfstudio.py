"""nerfstudio scenes: one transforms.json as nerfstudio's `ns-process-data` (and its Polycam,
Record3D, Metashape, ... importers) writes it, read as nerfstudio's own data parser reads it.

What the file holds and how it is read:

- `camera_model` (global; a frame may repeat it): SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL
  and OPENCV are nerfstudio's perspective camera, with OpenCV's radial-tangential distortion from
  whichever of k1 k2 k3 p1 p2 are given; OPENCV_FISHEYE is the equidistant fisheye with k1..k4
  (`ngpkit.cameras.rays`). Absent, nerfstudio's default, the perspective camera. Any other model
  (EQUIRECTANGULAR, FISHEYE624, ...) is refused by name, and so is a non-zero k4 on a perspective
  camera (nerfstudio's r^8 term, which OpenCV's five-coefficient model has no place for).
- Intrinsics fl_x fl_y cx cy w h and the distortion keys, global or per frame (a frame's value
  overrides the global one for that frame); cx, cy are in pixels with pixel centres at +0.5, as
  in ngpkit.
- `transform_matrix`: camera-to-world in OpenGL axes, in the file's own world frame: that is the
  dataset's frame, and the poses are used as they are.
- `applied_transform` (3x4): what `ns-process-data` already applied to the poses of the capture
  it converted (for COLMAP, the world's y and z swapped and z negated, so that z is up): in
  nerfstudio's words, "the transformation to saved coordinates from original data coordinates".
  transform_matrix is already in the saved coordinates, so nothing maps the poses back;
  applied_transform only relates this frame to the original capture's (nerfstudio composes it
  into its dataparser_transforms.json for the same purpose). It is checked to be a rigid map and
  kept in `meta`, with `applied_scale` where given.
- `mask_path` per frame, relative to the json (`ngpkit.data.masks`: black = leave the pixel out,
  as nerfstudio's masks mean).
- `depth_file_path` per frame: warned about once and not read. ngpkit trains no depth loss, and
  the maps' unit is not in the file (nerfstudio's `depth_unit_scale_factor`, a training option,
  1e-3 by default), so reading them would add nothing a run uses; the colour images and poses
  are complete without them, so the scene is not refused.
- `ply_file_path` (the sparse points of the capture): not read, only noted in `meta`; the scene's
  bounds come from the cameras.
- `train_filenames` / `val_filenames` / `test_filenames`: the splits, by file_path, where given
  (nerfstudio's "filename" splits); otherwise every 8th view (0, 8, ...) by file_path order is
  held out as "test", ngpkit's rule for single-file datasets (nerfstudio's default holds out a
  tenth, spread evenly).

The scene frame is nerfstudio's: the poses centred on the mean camera centre and scaled so the
farthest camera coordinate is 1 (`auto_scale_poses`; nerfstudio also rotates the mean up onto +z,
which ngpkit's methods do not need). The region of interest is nerfstudio's scene box [-1, 1]^3;
for an object on a known background (RGBA images) everything seen lies inside it
(`extent_scale` 1), for a capture in real surroundings its extent is unknown (None). Near/far per
view enclose the box.
"""

from __future__ import annotations

import warnings
from pathlib import Path, PurePosixPath

import numpy as np

from ngpkit.cameras import Normalization
from ngpkit.data.background import default_background
from ngpkit.data.blender import frames_of
from ngpkit.data.formats import DatasetFormat
from ngpkit.data.instant_ngp import frame_camera, frame_views
from ngpkit.data.kinds import detect_kind
from ngpkit.data.masks import load_masks
from ngpkit.data.scene import Scene
from ngpkit.data.views import (
    ViewSpec,
    get_number,
    holdout_splits,
    load_views,
    near_far_from_aabb,
    normalize_views,
    read_json,
)
from ngpkit.errors import DatasetError

PERSPECTIVE = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
FISHEYE = "OPENCV_FISHEYE"
CAMERA_MODELS = PERSPECTIVE + (FISHEYE,)
# instant-ngp's scene keys: a transforms.json carrying any of them is instant-ngp's
NGP_SCENE_KEYS = ("aabb_scale", "scale", "offset", "is_fisheye", "white_transparent")
# keys only nerfstudio writes
NERFSTUDIO_KEYS = ("camera_model", "applied_transform", "applied_scale", "train_filenames", "val_filenames",
                   "test_filenames", "orientation_override")
SPLITS = ("train", "val", "test")
BOX = np.array([[-1.0] * 3, [1.0] * 3], dtype=np.float32)  # nerfstudio's scene box (scene_scale 1)


def is_nerfstudio(data: dict) -> bool:
    """Whether a parsed transforms json is nerfstudio's: one of its own keys (globally, or
    camera_model in a frame) and none of instant-ngp's scene keys."""
    if any(k in data for k in NGP_SCENE_KEYS):
        return False
    if any(k in data for k in NERFSTUDIO_KEYS):
        return True
    frames = data.get("frames")
    return isinstance(frames, list) and any(isinstance(f, dict) and "camera_model" in f for f in frames)


def nerfstudio_camera(values: dict, source: Path, where: str) -> dict:
    """Intrinsics and distortion of one frame from its merged (global + frame) keys, as nerfstudio
    reads them: the camera model by name (perspective by default), k4 only for the fisheye."""
    model = values.get("camera_model", "OPENCV")
    if model not in CAMERA_MODELS:
        raise DatasetError(f"{source}: {where}: camera_model {model!r} is not supported (ngpkit reads "
                           f"{', '.join(CAMERA_MODELS)})")
    if model != FISHEYE and get_number(values, "k4", source, where, default=0.0):
        raise DatasetError(f"{source}: {where}: 'k4' with camera_model {model}: OpenCV's radial-tangential model "
                           "has no k4 term (only OPENCV_FISHEYE uses k1..k4)")
    known = {k: v for k, v in values.items() if k != "is_fisheye"}  # instant-ngp's key, not nerfstudio's
    return frame_camera({**known, "camera_model": FISHEYE if model == FISHEYE else "OPENCV"}, source, where)


def _rigid(value, source: Path, key: str, shape: tuple[int, int]) -> np.ndarray:
    """A rigid map (rotation and translation) of `shape`, named on a bad value."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{source}: '{key}' is not a numeric matrix") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise DatasetError(f"{source}: '{key}' must be {shape[0]}x{shape[1]} finite numbers, got {value!r:.80}")
    rot = m[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-4 or np.linalg.det(rot) < 0:
        raise DatasetError(f"{source}: '{key}' is not a rotation and a translation")
    return m


def _file_key(rel: str) -> str:
    """A file_path as a comparable key ("./images/a.png" and "images/a.png" alike)."""
    return PurePosixPath(rel.replace("\\", "/")).as_posix().removeprefix("./")


def _splits(data: dict, views: list[ViewSpec], files: set[str], source: Path) -> dict[str, np.ndarray]:
    """The views of each `{split}_filenames` list, else every 8th held out (see the module
    docstring); `files` are every frame's file_path keys, the frames skipped for a missing image
    included (their names in a list are passed over)."""
    lists = {s: data[f"{s}_filenames"] for s in SPLITS if f"{s}_filenames" in data}
    if not lists:
        return holdout_splits(len(views))
    index = {_file_key(v.rel): i for i, v in enumerate(views)}
    out = {}
    for split, names in lists.items():
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise DatasetError(f"{source}: '{split}_filenames' must be a list of file paths")
        unknown = [n for n in names if _file_key(n) not in files]
        if unknown:
            raise DatasetError(f"{source}: '{split}_filenames' names {unknown[0]!r}, which is no frame's file_path")
        out[split] = np.array(sorted(index[k] for k in map(_file_key, names) if k in index), dtype=np.int64)
    if "train" not in out:
        raise DatasetError(f"{source}: split lists without 'train_filenames'")
    return out


def _normalization(views: list[ViewSpec]) -> Normalization:
    """nerfstudio's centring and auto scale: the mean camera centre to the origin, the farthest
    camera coordinate to 1."""
    centres = np.stack([v.c2w[:3, 3] for v in views])
    centre = centres.mean(axis=0)
    reach = float(np.abs(centres - centre).max())
    scale = 1.0 / reach if reach > 1e-12 else 1.0
    return Normalization(scale=scale, offset=tuple(float(v) for v in -centre * scale))


def _notes(data: dict, frames: list, source: Path) -> dict:
    """What the scene keeps of the keys it does not read, checked; one warning for depth maps."""
    meta: dict = {}
    if "applied_transform" in data:
        meta["applied_transform"] = _rigid(data["applied_transform"], source, "applied_transform", (3, 4)).tolist()
    if "applied_scale" in data:
        meta["applied_scale"] = get_number(data, "applied_scale", source)
    if "ply_file_path" in data:
        meta["ply_file_path"] = f"{data['ply_file_path']} (not read: the bounds come from the cameras)"
    depths = sum(1 for f in frames if isinstance(f, dict) and "depth_file_path" in f)
    if depths:
        warnings.warn(f"{source}: {depths} frame(s) name a depth_file_path; depth maps are not read (ngpkit trains "
                      "without depth supervision, and their unit is a nerfstudio training option)", stacklevel=3)
        meta["depth_file_path"] = f"{depths} frame(s), not read"
    return meta


def load_nerfstudio(path: Path, downscale: int = 1, strict: bool = False, allow_outside_paths: bool = False) -> Scene:
    """Read a nerfstudio scene: `path` is its transforms.json (or another json of that form) or the
    folder holding transforms.json; every image and mask it names must lie inside that folder
    unless `allow_outside_paths` (see the module docstring for what each key means)."""
    source = path if path.is_file() else path / "transforms.json"
    root = source.parent
    data = read_json(source)
    frames = frames_of(data, source)
    meta = _notes(data, frames, source)
    views = frame_views(data, source, None, "", camera=nerfstudio_camera)
    views.sort(key=lambda v: v.rel)
    files = {_file_key(v.rel) for v in views}
    norm = _normalization(views)
    normalize_views(views, norm)
    views, images, cameras = load_views(views, downscale, strict, str(root), root, allow_outside_paths)
    c2w = cameras.c2w.double().numpy()
    near, far = near_far_from_aabb(c2w, BOX)
    alpha = any(img.shape[-1] == 4 for img in images)
    kind = detect_kind(c2w, alpha)
    return Scene(
        format="nerfstudio",
        root=root,
        names=[v.name for v in views],
        images=images,
        cameras=cameras,
        splits=_splits(data, views, files, source),
        aabb=BOX.copy(),
        near=near,
        far=far,
        kind=kind,
        background=default_background(images),
        extent_scale=1.0 if kind == "object" else None,
        normalization=norm,
        masks=load_masks(views, images),
        meta={**meta, "camera_model": data.get("camera_model", "OPENCV (default)"), "downscale": downscale},
    )


def _detect(path: Path) -> bool:
    """A json file (or a folder's transforms.json) that `is_nerfstudio`."""
    if path.is_dir():
        path = path / "transforms.json"
    if not (path.is_file() and path.suffix == ".json"):
        return False
    try:
        return is_nerfstudio(read_json(path))
    except DatasetError:
        return False  # unreadable: the reader that claims the file names what is wrong


FORMAT = DatasetFormat(
    name="nerfstudio",
    detect=_detect,
    load=load_nerfstudio,
    expects="nerfstudio's transforms.json with camera_model",
)
