"""A trained run's scene in other tools' formats: nerfstudio's transforms.json and a COLMAP model
(`ngp export nerfstudio|colmap`), so that nerfstudio, gaussian-splatting trainers and COLMAP
itself can start from what ngpkit read and learned.

What is written is the scene as the run's data sees it: every view of every split, its image
exactly as the run read it (after the run's downscale, as PNG: lossless, RGBA kept), its mask
where it has one, its intrinsics and lens model at that resolution, and its pose in the
dataset's own frame (the run's normalisations undone, OpenGL axes for nerfstudio, COLMAP's
world-to-camera in OpenCV axes for COLMAP). When the run refined its poses (`model.pose_refine`),
the training views get the refined poses (`ngpkit.cameras.refinement.corrected_c2w`); held-out
views keep the given ones, as they were scored. Image files are flat: `images/<view name with
'/' as '_'>.png`. Points: none by default (a run keeps no sparse points); with `points_every`,
points from the rendered depth of every K-th training view (`ngpkit.export.geometry.view_points`),
for the trainers that start from a point cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ngpkit.cameras import MODEL_NAMES, OPENCV, OPENCV_FISHEYE, PINHOLE
from ngpkit.cameras.refinement import corrected_c2w
from ngpkit.data.scene import Scene
from ngpkit.errors import NgpError
from ngpkit.runio import write_json

IMAGES_DIR, MASKS_DIR = "images", "masks"
PLY_NAME = "sparse_pc.ply"  # nerfstudio's name for the points of a scene (ply_file_path)
MAX_POINTS = 200_000
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: y and z flip


@dataclass
class SceneExport:
    """The views to write, in the run's order: the data scene's images, masks and intrinsics with
    dataset-frame poses (float64, OpenGL axes)."""

    data: Scene  # the run's views (images, masks, intrinsics, splits; poses in the method's frame)
    files: list[str]  # per view, its image file name under images/
    c2w: np.ndarray  # (N, 4, 4) camera-to-world in the dataset's frame
    refined: bool  # training poses are the run's refined ones
    points: np.ndarray | None = None  # (P, 3) dataset frame
    colors: np.ndarray | None = None  # (P, 3) uint8


def file_names(names: list[str]) -> list[str]:
    """Flat, unique PNG names for view names ("train/r_0" -> "train_r_0.png")."""
    out, seen = [], set()
    for name in names:
        stem = name.replace("\\", "_").replace("/", "_").strip("._") or "view"
        candidate, k = f"{stem}.png", 1
        while candidate.lower() in seen:
            candidate, k = f"{stem}_{k}.png", k + 1
        seen.add(candidate.lower())
        out.append(candidate)
    return out


def scene_export(task, points_every: int | None = None, min_opacity: float = 0.9) -> SceneExport:
    """What `write_nerfstudio` / `write_colmap` write for a radiance run reopened with its images:
    `task.scene` (the run's views in the method's frame, with their images and masks) and the
    pose corrections in the task's state (its checkpoint's "pose_refinement": one (w, u) row per
    training view, in the order of the train split)."""
    scene = task.scene
    if not len(scene.images):
        raise NgpError(f"{scene.root}: the run was opened without its images")
    c2w = scene.cameras.c2w.double()
    refinement = task.state_dict().get("pose_refinement")
    if refinement is not None:
        c2w = corrected_c2w(c2w, torch.as_tensor(scene.train_indices()), refinement["delta"].double())
    world = scene.normalization.c2w_to_world(c2w.numpy())
    out = SceneExport(data=scene, files=file_names(list(scene.names)), c2w=world, refined=refinement is not None)
    if points_every is not None:
        out.points, out.colors = field_points(task, points_every, min_opacity)
    return out


def field_points(task, every: int, min_opacity: float) -> tuple[np.ndarray, np.ndarray]:
    """Coloured points (dataset frame) from the rendered depth of every `every`-th training view,
    at most MAX_POINTS (an even random choice)."""
    from ngpkit.export.geometry import view_points
    from ngpkit.progress import bar

    rig = task.scene.rig()
    points, colors = [], []
    for index in bar(range(0, len(rig), every), desc="rendering depth for points", unit="view"):
        p, c = view_points(task, rig, index, min_opacity)
        points.append(p)
        colors.append(c)
    xyz = np.concatenate(points)
    if len(xyz) == 0:
        raise NgpError(f"--points-every {every}: no rendered pixel is opaque enough to make a point; lower "
                       "--min-opacity")
    rgb = (np.clip(np.concatenate(colors), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if len(xyz) > MAX_POINTS:
        pick = np.sort(np.random.default_rng(0).choice(len(xyz), MAX_POINTS, replace=False))
        xyz, rgb = xyz[pick], rgb[pick]
    return xyz, rgb


def write_images(export: SceneExport, folder: Path) -> int:
    """images/ (and masks/ where the data has masks: 255 keep, 0 leave out; views without one get
    an all-keep mask, since a mask folder needs one per image); returns the masks written."""
    (folder / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
    data, masks = export.data, 0
    for i, name in enumerate(export.files):
        Image.fromarray(np.asarray(data.images[i])).save(folder / IMAGES_DIR / name)
        if data.masks is not None:
            (folder / MASKS_DIR).mkdir(exist_ok=True)
            mask = data.mask(i)
            keep = np.ones(data.images[i].shape[:2], bool) if mask is None else mask
            Image.fromarray(keep.astype(np.uint8) * 255).save(folder / MASKS_DIR / name)
            masks += 1
    return masks


def _split_lists(export: SceneExport) -> dict:
    """nerfstudio's split lists (it asks for train and, to evaluate, val and test): each split's
    files, val and test standing in for each other when only one is there; none without a held-out
    split."""
    splits = {k: [f"{IMAGES_DIR}/{export.files[int(i)]}" for i in v] for k, v in export.data.splits.items()}
    held = splits.get("val") or splits.get("test")
    if "train" not in splits or not held:
        return {}
    return {"train_filenames": splits["train"], "val_filenames": splits.get("val") or held,
            "test_filenames": splits.get("test") or held}


def _nerfstudio_camera_model(models: set[int]) -> str:
    if len(models - {PINHOLE}) > 1 or (OPENCV_FISHEYE in models and PINHOLE in models):
        listed = ", ".join(MODEL_NAMES[m] for m in sorted(models))
        raise NgpError(f"the run's views mix camera models ({listed}); nerfstudio's transforms.json has one "
                       "camera_model: use ngp export colmap")
    return "OPENCV_FISHEYE" if OPENCV_FISHEYE in models else ("OPENCV" if OPENCV in models else "PINHOLE")


def _nerfstudio_intrinsics(cameras, i: int, fisheye: bool) -> dict:
    k1, k2, p1, p2, k3, k4 = (float(v) for v in cameras.dist[i].tolist())
    keys = {"w": int(cameras.width[i]), "h": int(cameras.height[i]), "fl_x": float(cameras.fx[i]),
            "fl_y": float(cameras.fy[i]), "cx": float(cameras.cx[i]), "cy": float(cameras.cy[i])}
    if fisheye:
        return {**keys, "k1": k1, "k2": k2, "k3": k3, "k4": k4}
    return {**keys, "k1": k1, "k2": k2, "k3": k3, "p1": p1, "p2": p2}


def write_nerfstudio(export: SceneExport, folder: Path) -> dict:
    """transforms.json (nerfstudio's: camera_model, intrinsics global when every view shares them
    else per frame, the split lists, ply_file_path with points), images/, masks/ and
    sparse_pc.ply into `folder`; returns a summary."""
    data = export.data
    cams = data.cameras
    model = _nerfstudio_camera_model({int(m) for m in cams.model.tolist()})
    intrinsics = [_nerfstudio_intrinsics(cams, i, model == "OPENCV_FISHEYE") for i in range(len(data))]
    shared = all(k == intrinsics[0] for k in intrinsics)
    masks = write_images(export, folder)
    frames = []
    for i, name in enumerate(export.files):
        frame = {"file_path": f"{IMAGES_DIR}/{name}", "transform_matrix": export.c2w[i].tolist()}
        if data.masks is not None:
            frame["mask_path"] = f"{MASKS_DIR}/{name}"
        frames.append(frame if shared else {**frame, **intrinsics[i]})
    out: dict = {"camera_model": model, **(intrinsics[0] if shared else {}), "frames": frames, **_split_lists(export)}
    if export.points is not None:
        _write_ply(folder / PLY_NAME, export.points, export.colors)
        out["ply_file_path"] = PLY_NAME
    write_json(folder / "transforms.json", out)
    return {"views": len(frames), "masks": masks, "camera_model": model, "points": _count(export),
            "refined_poses": export.refined}


def _write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    import trimesh

    colours = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    trimesh.PointCloud(xyz, colors=colours).export(path)


def _count(export: SceneExport) -> int:
    return 0 if export.points is None else int(len(export.points))


def colmap_camera(cameras, i: int) -> tuple[str, list[float]]:
    """(COLMAP model name, params) of view `i`: PINHOLE, OPENCV (k3 = 0), FULL_OPENCV (k3, with zero
    rational terms) or OPENCV_FISHEYE."""
    k1, k2, p1, p2, k3, k4 = (float(v) for v in cameras.dist[i].tolist())
    base = [float(cameras.fx[i]), float(cameras.fy[i]), float(cameras.cx[i]), float(cameras.cy[i])]
    model = int(cameras.model[i])
    if model == OPENCV_FISHEYE:
        return "OPENCV_FISHEYE", base + [k1, k2, k3, k4]
    if model == OPENCV and k3:
        return "FULL_OPENCV", base + [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
    if model == OPENCV:
        return "OPENCV", base + [k1, k2, p1, p2]
    return "PINHOLE", base


def write_colmap(export: SceneExport, folder: Path, text: bool = False) -> dict:
    """A COLMAP model in sparse/0 (binary, or text with `text`: cameras, images, points3D; one
    camera per distinct intrinsics, points with empty tracks) and images/, masks/ beside it, the
    layout COLMAP, ngpkit's reader and gaussian-splatting trainers read; returns a summary."""
    import pycolmap

    data = export.data
    cams = data.cameras
    rec = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    for i, name in enumerate(export.files):
        model, params = colmap_camera(cams, i)
        key = (model, int(cams.width[i]), int(cams.height[i]), tuple(params))
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=key[1], height=key[2], params=params,
                                                            camera_id=camera_ids[key]))
        w2c = np.linalg.inv(export.c2w[i] @ OPENGL_TO_OPENCV)
        image = pycolmap.Image(name=name, camera_id=camera_ids[key], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(matrix=w2c[:3]))
    if export.points is not None:
        for xyz, rgb in zip(export.points.astype(np.float64), export.colors.astype(np.uint8)):
            rec.add_point3D(xyz, pycolmap.Track(), rgb)
    masks = write_images(export, folder)
    sparse = folder / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write_binary)(str(sparse))
    models = sorted({k[0] for k in camera_ids})
    return {"views": len(export.files), "masks": masks, "cameras": len(camera_ids), "camera_models": models,
            "points": _count(export), "refined_poses": export.refined, "model": "text" if text else "binary"}


def summary_line(summary: dict, out: Path, what: str) -> str:
    """One line saying what was written."""
    extras = [f"{summary['masks']} masks" if summary["masks"] else "", f"{summary['points']:,} points"
              if summary["points"] else "no points", "refined training poses" if summary["refined_poses"] else ""]
    return f"wrote {what} {out}: {summary['views']} views, " + ", ".join(e for e in extras if e)
