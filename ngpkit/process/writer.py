"""A COLMAP model -> an instant-ngp scene: transforms.json, sparse/0 and points.ply.

Poses follow instant-ngp's scripts/colmap2nerf.py step by step, so that a scene processed here
lines up with one that script makes: camera-to-world from COLMAP's world-to-camera, camera y and
z negated (OpenCV -> OpenGL axes), world x and y swapped and z negated, the mean camera up
rotated onto +z, the origin moved to the point the optical axes pass closest to (weighted by how
far from parallel each pair is), and the mean camera distance scaled to 4. The sparse points get
the same similarity transform and choose `aabb_scale`: the smallest power of two whose box (in
instant-ngp's coordinates x * 0.33 + 0.5) holds 99% of them, clamped to 1..128.

Intrinsics are global when every view shares one camera, else written per frame. COLMAP's
principal point uses pixel centres at +0.5, as instant-ngp and ngpkit do, so it is copied as is.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ngpkit.errors import DatasetError
from ngpkit.runio import write_json

NGP_SCALE = 0.33  # instant-ngp's default `scale` (the reader's default too)
POINT_QUANTILE = 99.0
AABB_RANGE = (1, 128)
IMAGES_DIR = "images"
PLY_NAME = "points.ply"
# COLMAP model -> names of its parameters, in order.
PARAMS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
}


def camera_keys(camera) -> dict:
    """instant-ngp intrinsics of a pycolmap camera (fl_x fl_y cx cy w h, angles, distortion)."""
    model = camera.model_name
    if model not in PARAMS:
        raise DatasetError(f"camera {camera.camera_id}: COLMAP model {model} is not supported (have {', '.join(PARAMS)})")
    p = dict(zip(PARAMS[model], (float(v) for v in camera.params)))
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    w, h = int(camera.width), int(camera.height)
    keys = {
        "camera_angle_x": 2.0 * math.atan(0.5 * w / fx),
        "camera_angle_y": 2.0 * math.atan(0.5 * h / fy),
        "fl_x": fx,
        "fl_y": fy,
        "cx": p["cx"],
        "cy": p["cy"],
        "w": w,
        "h": h,
    }
    if model == "OPENCV_FISHEYE":
        keys.update({k: p[k] for k in ("k1", "k2", "k3", "k4")}, is_fisheye=True)
    else:
        keys.update({k: p.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")})
    return keys


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation taking direction a onto direction b (colmap2nerf's rotmat)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-10:  # opposite: a half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k * ((1.0 - c) / (float(v @ v) + 1e-10))


def _focus_point(c2w: np.ndarray) -> np.ndarray:
    """The weighted mean of the points where each pair of optical axes passes closest (in front of
    both cameras), weights |d_a x d_b|^2 (colmap2nerf's closest_point_2_lines over all pairs)."""
    o, d = c2w[:, :3, 3], c2w[:, :3, 2]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    total, weight = np.zeros(3), 0.0
    for i in range(len(o)):
        c = np.cross(d[i], d)
        denom = np.einsum("ij,ij->i", c, c)
        t = o - o[i]
        ta = np.einsum("ij,ij->i", t, np.cross(d, c)) / (denom + 1e-10)
        tb = np.einsum("ij,ij->i", t, np.cross(d[i], c)) / (denom + 1e-10)
        ta, tb = np.minimum(ta, 0.0), np.minimum(tb, 0.0)
        p = 0.5 * (o[i] + ta[:, None] * d[i] + o + tb[:, None] * d)
        keep = denom > 1e-5
        total += (p[keep] * denom[keep, None]).sum(axis=0)
        weight += float(denom[keep].sum())
    return total / weight if weight > 0 else np.zeros(3)


def ngp_frame(c2w_opencv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL camera-to-world poses (N, 4, 4) in instant-ngp's world, and the 4x4 similarity
    `world` that maps COLMAP world points there (p_ngp = world @ p_colmap)."""
    c2w = np.array(c2w_opencv, dtype=np.float64)
    c2w[:, :3, 1:3] *= -1.0
    swap = np.array([[0.0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]])
    c2w = swap @ c2w
    rot = np.eye(4)
    rot[:3, :3] = _rotation_onto(c2w[:, :3, 1].sum(axis=0), np.array([0.0, 0.0, 1.0]))
    c2w = rot @ c2w
    shift = np.eye(4)
    shift[:3, 3] = -_focus_point(c2w)
    c2w = shift @ c2w
    mean_dist = float(np.linalg.norm(c2w[:, :3, 3], axis=-1).mean())
    scale = np.diag([4.0 / mean_dist] * 3 + [1.0]) if mean_dist > 0 else np.eye(4)
    c2w[:, :3, 3] *= scale[0, 0]
    return c2w, scale @ shift @ rot @ swap


def aabb_scale_for(points: np.ndarray) -> int:
    """Smallest power of two whose instant-ngp box holds POINT_QUANTILE % of `points` (N, 3)."""
    if len(points) == 0:
        return 1
    extent = float(np.percentile(np.abs(points).max(axis=-1), POINT_QUANTILE))
    need = 2.0 * NGP_SCALE * extent
    lo, hi = AABB_RANGE
    return int(min(max(2 ** math.ceil(math.log2(max(need, 1e-9))), lo), hi))


def model_arrays(rec) -> dict:
    """Names, OpenCV camera-to-world poses, camera ids of the registered images (sorted by name)
    and the sparse points with colours."""
    images = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
    c2w = np.tile(np.eye(4), (len(images), 1, 1))
    for k, im in enumerate(images):
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        c2w[k] = np.linalg.inv(w2c)
    points = rec.points3D
    xyz = np.array([p.xyz for p in points.values()], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in points.values()], dtype=np.uint8).reshape(-1, 3)
    return {"names": [im.name for im in images], "camera_ids": [int(im.camera_id) for im in images], "c2w": c2w, "xyz": xyz, "rgb": rgb}


def transforms(rec) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """The transforms.json dict of a model, its points in that frame, their colours and the
    world similarity."""
    arrays = model_arrays(rec)
    if not arrays["names"]:
        raise DatasetError("the COLMAP model has no registered images")
    c2w, world = ngp_frame(arrays["c2w"])
    xyz = arrays["xyz"] @ world[:3, :3].T + world[:3, 3]
    cameras = {cid: camera_keys(rec.camera(cid)) for cid in sorted(set(arrays["camera_ids"]))}
    shared = len(cameras) == 1
    out: dict = dict(next(iter(cameras.values()))) if shared else {}
    out["aabb_scale"] = aabb_scale_for(xyz)
    out["ply_file_path"] = PLY_NAME
    frames = []
    for name, cid, pose in zip(arrays["names"], arrays["camera_ids"], c2w):
        frame = {"file_path": f"{IMAGES_DIR}/{name}", "transform_matrix": pose.tolist()}
        if not shared:
            frame.update(cameras[cid])
        frames.append(frame)
    out["frames"] = frames
    return out, xyz, arrays["rgb"], world


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary PLY of coloured points (trimesh writes it)."""
    import trimesh

    colours = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    trimesh.PointCloud(xyz, colors=colours).export(path)


def write_scene(rec, out: Path) -> dict:
    """Write transforms.json, sparse/0 (binary COLMAP model) and points.ply into the folder `out`
    (whose images/ already holds the images); return the transforms dict and the world similarity."""
    data, xyz, rgb, world = transforms(rec)
    sparse = out / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write(sparse)
    write_ply(out / PLY_NAME, xyz, rgb)
    write_json(out / "transforms.json", data)
    return {"transforms": data, "world_from_colmap": world}
