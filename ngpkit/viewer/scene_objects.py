"""What the 3D view shows besides the render: the training cameras as frustums (with thumbnails
of their images when the scene has them), the scene box, and the sparse points `ngp process`
writes (SCENE/points.ply, named by transforms.json's `ply_file_path`). Everything is placed in
the method's frame, the frame the viewer's cameras and renders use."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from ngpkit.cameras import CameraRig, Normalization
from ngpkit.viewer.camera import viser_pose

log = logging.getLogger("ngpkit.viewer")

MAX_FRUSTUMS = 300  # more training views are shown evenly subsampled
THUMBNAIL_SIDE = 96  # longer side of a frustum's thumbnail, pixels
MAX_POINTS = 200_000  # sparse points shown at most (evenly subsampled)


def frustum_scale(rig: CameraRig) -> float:
    """Frustum depth: a tenth of the median distance from a training camera to its nearest neighbour
    (or a twentieth of their distance to the centre for a single camera)."""
    pos = rig.c2w()[:, :3, 3]
    if len(pos) > 1:
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        spacing = float(np.median(d.min(axis=1)))
    else:
        spacing = 0.0
    if not spacing > 0:
        spacing = 0.25 * float(np.linalg.norm(pos[0] - rig.center)) or 1.0
    return 0.1 * spacing


def thumbnail(image: np.ndarray, background: str) -> np.ndarray:
    """A uint8 RGB thumbnail (longer side THUMBNAIL_SIDE) of a uint8 view image, alpha composited
    by the scene's background rule."""
    from PIL import Image

    from ngpkit.data.background import composite_image
    from ngpkit.imsave import to_uint8

    h, w = image.shape[:2]
    s = THUMBNAIL_SIDE / max(h, w)
    small = Image.fromarray(image).resize((max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR)
    return to_uint8(composite_image(np.asarray(small), background))


def train_images(scene) -> list[np.ndarray] | None:
    """The scene's training images in training order, or None when it holds no images."""
    images = getattr(scene, "images", None)
    if images is None or not len(images):
        return None
    return [images[int(i)] for i in scene.train_indices()]


def add_training_cameras(server, rig: CameraRig, images: list | None = None, background: str = "none",
                         on_click=None) -> list[tuple[int, object]]:
    """One frustum per training view (at most MAX_FRUSTUMS), with a thumbnail of `images` (training
    order) when given; `on_click(event, c2w, fov_y_deg)` is called when one is clicked. Returns
    (training position, handle) pairs."""
    keep = np.unique(np.linspace(0, len(rig) - 1, min(len(rig), MAX_FRUSTUMS)).round().astype(int))
    scale = frustum_scale(rig)
    c2w = rig.c2w()
    handles = []
    for k in (int(k) for k in keep):
        cam = rig.cameras[k]
        w, h, fy = int(cam.width[0]), int(cam.height[0]), float(cam.fy[0])
        fov_y = 2.0 * math.atan(0.5 * h / fy)
        thumb = thumbnail(images[k], background) if images is not None and k < len(images) else None
        wxyz, position = viser_pose(c2w[k])
        handle = server.scene.add_camera_frustum(f"/training_cameras/{k}", fov=fov_y, aspect=w / h, scale=scale,
                                                 thickness=1.5, thickness_units="screen", image=thumb, format="jpeg",
                                                 wxyz=wxyz, position=position, color=(40, 90, 200))
        if on_click is not None:
            pose, fov_deg = c2w[k].copy(), math.degrees(fov_y)
            handle.on_click(lambda event, pose=pose, fov_deg=fov_deg: on_click(event, pose, fov_deg))
        handles.append((k, handle))
    return handles


def set_thumbnails(frustums: list[tuple[int, object]], images: list, background: str) -> int:
    """Give the frustums of `add_training_cameras` thumbnails of `images` (training order); returns how many."""
    done = 0
    for k, handle in frustums:
        if k < len(images):
            handle.image = thumbnail(images[k], background)
            done += 1
    return done


def add_scene_box(server, aabb: np.ndarray):
    """The scene's region of interest (method frame) as a wireframe box."""
    lo, hi = np.asarray(aabb, dtype=np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        return None
    return server.scene.add_box("/scene_box", color=(230, 120, 20), dimensions=tuple(hi - lo), wireframe=True,
                                position=tuple((lo + hi) / 2.0), cast_shadow=False, receive_shadow=False)


def sparse_points_file(root: Path | None) -> Path | None:
    """The point cloud a scene names (transforms.json's `ply_file_path`), or None."""
    if root is None:
        return None
    root = Path(root)
    transforms = (root if root.is_dir() else root.parent) / "transforms.json"
    try:
        name = json.loads(transforms.read_text()).get("ply_file_path")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(name, str) or not name:
        return None
    path = transforms.parent / name
    return path if path.is_file() else None


def read_points(path: Path, to_method: Normalization) -> tuple[np.ndarray, np.ndarray]:
    """(xyz in the method's frame (N, 3) float32, colours (N, 3) uint8) of a PLY point cloud in the
    dataset's frame, at most MAX_POINTS of them."""
    import trimesh

    cloud = trimesh.load(path, process=False)
    xyz = np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    colors = getattr(cloud, "colors", None)
    rgb = (np.asarray(colors)[:, :3].astype(np.uint8) if colors is not None and len(colors) == len(xyz)
           else np.full((len(xyz), 3), 160, np.uint8))
    finite = np.all(np.isfinite(xyz), axis=1)
    xyz, rgb = xyz[finite], rgb[finite]
    if len(xyz) > MAX_POINTS:
        keep = np.linspace(0, len(xyz) - 1, MAX_POINTS).round().astype(int)
        xyz, rgb = xyz[keep], rgb[keep]
    m = to_method.matrix().numpy()
    return (xyz @ m[:3, :3].T + m[:3, 3]).astype(np.float32), rgb


def add_sparse_points(server, scene, point_size: float):
    """The scene's sparse points, if it names a point cloud; a bad file is logged, not raised."""
    path = sparse_points_file(getattr(scene, "root", None))
    if path is None:
        return None
    try:
        xyz, rgb = read_points(path, scene.normalization)
    except Exception as exc:  # a damaged point cloud must not stop the viewer
        log.warning("sparse points %s not shown: %s", path, exc)
        return None
    if not len(xyz):
        return None
    return server.scene.add_point_cloud("/sparse_points", points=xyz, colors=rgb, point_size=point_size,
                                        point_shape="circle", precision="float32")
