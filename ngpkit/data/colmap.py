"""COLMAP sparse reconstructions: sparse/0/ (or sparse/, or the folder itself) with cameras and
images (.bin or .txt, .bin preferred when both exist), optional points3D, and the images in
images/ (or images_F/ for a downscale that F divides, as in the mip-NeRF 360 layout).

- Camera models PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV (radial-tangential),
  FULL_OPENCV without its rational terms (k4 = k5 = k6 = 0: OpenCV's k1 k2 p1 p2 k3) and
  OPENCV_FISHEYE (equidistant); others raise DatasetError naming the file and model.
- Poses: COLMAP stores world-to-camera in OpenCV axes (x right, y down, z forward); we take
  c2w = inv(w2c) and negate its y and z columns to get OpenGL axes.
- Normalization: the robust box (0.5th..99.5th percentile) of the 3D points, or of the camera
  centres when there are no points, is centred at the origin and its largest half-extent scaled
  to 1. The aabb is that point box padded by 5% (the cube [-1, 1]^3 without points).
- Near/far per view: the 0.1th / 99.9th percentile depth of the points the view observes (all
  points in front of it when it lists none), times 0.9 / 1.1; without points, bounds enclosing
  the aabb.
- Views are ordered by image name; every 8th (0, 8, 16, ...) is "test", the rest "train".
- Kind: `ngpkit.data.kinds.detect_kind` from the cameras.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, PINHOLE, Normalization
from ngpkit.data.background import default_background
from ngpkit.data.colmap_io import ColmapCamera, ColmapImage, model_file, read_cameras, read_images, read_points3d
from ngpkit.data.formats import DatasetFormat
from ngpkit.data.images import choose_image_folder, image_size, inside_dataset, resolve_image
from ngpkit.data.kinds import detect_kind
from ngpkit.data.masks import folder_mask, load_masks, mask_folder
from ngpkit.data.scene import Scene
from ngpkit.data.views import ViewSpec, check_pose, holdout_splits, load_views, near_far_from_aabb, normalize_views
from ngpkit.errors import DatasetError

SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")


REQUIRED = ("cameras", "images")  # model files a reconstruction needs (points3D is optional)


def _model_folders(root: Path) -> tuple[Path, ...]:
    return root / "sparse" / "0", root / "sparse", root


def find_sparse(root: Path) -> Path | None:
    """The folder holding cameras.* and images.*: sparse/0, sparse, or root itself."""
    for folder in _model_folders(root):
        if all(model_file(folder, stem) for stem in REQUIRED):
            return folder
    return None


def find_partial_model(root: Path) -> Path | None:
    """The first of sparse/0, sparse, root holding some COLMAP model file (cameras, images or
    points3D .bin/.txt) but not all the required ones: a model with a missing file."""
    for folder in _model_folders(root):
        present = [stem for stem in (*REQUIRED, "points3D") if model_file(folder, stem)]
        if present and not all(model_file(folder, stem) for stem in REQUIRED):
            return folder
    return None


def _missing_model_error(root: Path) -> DatasetError:
    partial = find_partial_model(root)
    if partial is None:
        return DatasetError(f"{root}: no COLMAP model (cameras and images .bin/.txt in sparse/0, sparse or the folder)")
    missing = [stem for stem in REQUIRED if not model_file(partial, stem)]
    present = ", ".join(p.name for p in sorted(partial.glob("*")) if p.suffix in (".bin", ".txt") and p.is_file())
    return DatasetError(f"{partial}: COLMAP model without {' and '.join(f'{m}.bin (or {m}.txt)' for m in missing)}; "
                        f"the folder has {present}")


def camera_intrinsics(cam: ColmapCamera, source: Path) -> tuple[float, float, float, float, int, np.ndarray]:
    """(fx, fy, cx, cy, model, dist[6]) of a COLMAP camera in ngpkit's camera models."""
    p = cam.params
    zero = np.zeros(6)
    if cam.model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2], PINHOLE, zero
    if cam.model == "PINHOLE":
        return p[0], p[1], p[2], p[3], PINHOLE, zero
    if cam.model in ("SIMPLE_RADIAL", "RADIAL"):
        k2 = p[4] if cam.model == "RADIAL" else 0.0
        dist = np.array([p[3], k2, 0, 0, 0, 0], dtype=np.float64)
        return p[0], p[0], p[1], p[2], (OPENCV if np.any(dist) else PINHOLE), dist
    if cam.model == "OPENCV":
        dist = np.array([p[4], p[5], p[6], p[7], 0, 0], dtype=np.float64)
        return p[0], p[1], p[2], p[3], (OPENCV if np.any(dist) else PINHOLE), dist
    if cam.model == "FULL_OPENCV":
        if np.any(p[9:12]):
            raise DatasetError(f"{source}: camera {cam.id}: FULL_OPENCV with rational terms k4 k5 k6 "
                               f"{p[9:12].tolist()} is not supported (OpenCV's k1 k2 p1 p2 k3 are)")
        dist = np.array([p[4], p[5], p[6], p[7], p[8], 0], dtype=np.float64)
        return p[0], p[1], p[2], p[3], (OPENCV if np.any(dist) else PINHOLE), dist
    if cam.model == "OPENCV_FISHEYE":
        return p[0], p[1], p[2], p[3], OPENCV_FISHEYE, np.array([p[4], p[5], 0, 0, p[6], p[7]], dtype=np.float64)
    raise DatasetError(
        f"{source}: camera {cam.id}: unsupported camera model '{cam.model}' (supported: {', '.join(SUPPORTED_MODELS)})"
    )


def qvec_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def image_c2w(img: ColmapImage, source: Path) -> np.ndarray:
    """OpenGL camera-to-world (4, 4) from a COLMAP world-to-camera (OpenCV axes) pose."""
    where = f"image '{img.name}'"
    q_norm = float(np.linalg.norm(img.qvec))
    if not (np.all(np.isfinite(img.qvec)) and np.all(np.isfinite(img.tvec)) and q_norm > 1e-12):
        raise DatasetError(f"{source}: {where}: invalid pose (quaternion {img.qvec.tolist()}, translation {img.tvec.tolist()})")
    rot = qvec_to_rotation(img.qvec)
    c2w = np.eye(4)
    c2w[:3, :3] = rot.T
    c2w[:3, 3] = -rot.T @ img.tvec
    c2w[:3, 1:3] *= -1.0
    return check_pose(c2w, source, where)


def robust_box(points: np.ndarray) -> np.ndarray:
    return np.stack([np.percentile(points, 0.5, axis=0), np.percentile(points, 99.5, axis=0)])


def load_colmap(root: Path, downscale: int = 1, strict: bool = False, allow_outside_paths: bool = False) -> Scene:
    """Read a COLMAP sparse model and its images (see the module docstring); the images the
    model names must lie inside `root` unless `allow_outside_paths`."""
    sparse = find_sparse(root)
    if sparse is None:
        raise _missing_model_error(root)
    cam_file, img_file = model_file(sparse, "cameras"), model_file(sparse, "images")
    cameras = read_cameras(cam_file)
    intrinsics = {cid: camera_intrinsics(cam, cam_file) for cid, cam in cameras.items()}
    records = sorted(read_images(img_file).values(), key=lambda im: im.name)
    if not records:
        raise DatasetError(f"{img_file}: no registered images")
    pts_file = model_file(sparse, "points3D")
    points = read_points3d(pts_file) if pts_file else None
    if points is not None and len(points.ids) == 0:
        points = None
    folder, folder_factor, rest = choose_image_folder(root, downscale)
    masks_in = mask_folder(root, folder)

    views = []
    for im in records:
        if im.camera_id not in cameras:
            raise DatasetError(f"{img_file}: image '{im.name}': camera {im.camera_id} is not in {cam_file.name}")
        cam = cameras[im.camera_id]
        fx, fy, cx, cy, model, dist = intrinsics[im.camera_id]
        path = inside_dataset(resolve_image(folder, im.name), root, f"{img_file}: image '{im.name}'",
                              allow_outside_paths)
        width, height = cam.width, cam.height
        if folder_factor > 1 and path is not None:
            # A pre-downscaled folder: scale the intrinsics by the actual size ratio.
            width, height = image_size(path)
            if abs(width * folder_factor - cam.width) > folder_factor or abs(height * folder_factor - cam.height) > folder_factor:
                raise DatasetError(
                    f"{path}: is {width}x{height}, not {cam.width}x{cam.height} / {folder_factor} "
                    f"(camera {cam.id} in {cam_file.name})"
                )
            sx, sy = width / cam.width, height / cam.height
            fx, fy, cx, cy = fx * sx, fy * sy, cx * sx, cy * sy
        views.append(
            ViewSpec(
                name=str(Path(im.name).with_suffix("")),
                source=img_file,
                where=f"image '{im.name}'",
                rel=os.path.relpath(folder / im.name, root),
                path=path,
                c2w=image_c2w(im, img_file),
                fx=float(fx),
                fy=float(fy),
                cx=float(cx),
                cy=float(cy),
                width=width,
                height=height,
                model=model,
                dist=dist,
                ref=im,
                mask_path=None if masks_in is None else folder_mask(masks_in, im.name),
            )
        )

    centres = np.stack([v.c2w[:3, 3] for v in views])
    box = robust_box(points.xyz) if points is not None else np.stack([centres.min(axis=0), centres.max(axis=0)])
    half = float((box[1] - box[0]).max()) / 2.0
    scale = 1.0 / half if half > 1e-12 else 1.0
    norm = Normalization(scale=scale, offset=tuple(float(v) for v in -(box[0] + box[1]) / 2.0 * scale))
    normalize_views(views, norm)
    if points is not None:
        lo, hi = box * scale + np.array(norm.offset)
        pad = 0.05 * float((hi - lo).max())
        aabb = np.stack([lo - pad, hi + pad]).astype(np.float32)
    else:
        aabb = np.array([[-1.0] * 3, [1.0] * 3], dtype=np.float32)

    views, images, cams = load_views(views, rest, strict, str(root), root, allow_outside_paths)
    near, far = near_far_from_aabb(np.stack([v.c2w for v in views]), aabb)
    if points is not None:
        xyz = points.xyz * scale + np.array(norm.offset)
        index = {int(pid): i for i, pid in enumerate(points.ids)}
        for i, v in enumerate(views):
            seen = [index[p] for p in v.ref.point3d_ids.tolist() if p in index]
            depth = _depths(xyz[seen] if seen else xyz, v.c2w)
            if depth.size == 0 and seen:
                depth = _depths(xyz, v.c2w)
            if depth.size:
                near[i] = 0.9 * np.percentile(depth, 0.1)
                far[i] = 1.1 * np.percentile(depth, 99.9)
    return Scene(
        format="colmap",
        root=root,
        names=[v.name for v in views],
        images=images,
        cameras=cams,
        splits=holdout_splits(len(views)),
        aabb=aabb,
        near=near,
        far=far,
        kind=detect_kind(cams.c2w.double().numpy(), any(img.shape[-1] == 4 for img in images)),
        background=default_background(images),
        extent_scale=None,  # the points box bounds the subject; the background reaches beyond it
        normalization=norm,
        masks=load_masks(views, images),
        meta={
            "sparse": str(sparse.relative_to(root)) if sparse != root else ".",
            "image_folder": folder.name,
            "folder_factor": folder_factor,
            "camera_models": sorted({cameras[im.camera_id].model for im in records}),
            "points3D": 0 if points is None else int(len(points.ids)),
            "downscale": downscale,
        },
    )


def _depths(xyz: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Depths along the viewing direction (-z in OpenGL axes) of the points in front of a camera."""
    z = -(xyz - c2w[:3, 3]) @ c2w[:3, 2]
    return z[z > 1e-9]


FORMAT = DatasetFormat(
    name="colmap",
    # a partial model is detected too, so that loading it names the missing file
    detect=lambda path: path.is_dir() and (find_sparse(path) is not None or find_partial_model(path) is not None),
    load=lambda path, downscale, strict, allow_outside_paths=False: load_colmap(
        path.parent if path.is_file() else path, downscale, strict, allow_outside_paths),
    expects="a COLMAP model (cameras and images .bin/.txt) in sparse/0, sparse or the folder",
)
