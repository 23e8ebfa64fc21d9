"""Writers of tiny datasets for the reader tests (numpy + PIL + struct; independent of ngpkit)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
from PIL import Image


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL camera-to-world (4, 4) at `eye` looking at `target` (camera -z towards it)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, cam_up, back, eye
    return m


def orbit_poses(n: int, radius: float = 4.0, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(n):
        theta = 2 * np.pi * i / n + rng.uniform(-0.1, 0.1)
        eye = radius * np.array([np.cos(theta), np.sin(theta), rng.uniform(0.2, 0.8)])
        poses.append(look_at(eye))
    return poses


def pattern(h: int, w: int, channels: int, seed: int) -> np.ndarray:
    """A distinct random uint8 image per seed (alpha with fully transparent and opaque pixels)."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, size=(h, w, channels), dtype=np.uint8)
    if channels == 4:
        img[..., 3] = rng.choice(np.array([0, 255, 128, 30], dtype=np.uint8), size=(h, w))
    return img


def make_blender(
    root: Path,
    splits: dict[str, int],
    size: tuple[int, int] = (8, 6),
    angle_x: float = 0.8,
    with_extension: bool = False,
) -> dict:
    """nerf_synthetic layout: transforms_{split}.json + {split}/r_{i}.png (RGBA). Returns what was written."""
    w, h = size
    written = {}
    seed = 0
    for split, n in splits.items():
        frames, images, poses = [], [], orbit_poses(n, seed=len(split))
        for i in range(n):
            img = pattern(h, w, 4, seed)
            seed += 1
            write_png(root / split / f"r_{i}.png", img)
            rel = f"./{split}/r_{i}" + (".png" if with_extension else "")
            frames.append({"file_path": rel, "rotation": 0.0, "transform_matrix": poses[i].tolist()})
            images.append(img)
        data = {"camera_angle_x": angle_x, "frames": frames}
        (root / f"transforms_{split}.json").write_text(json.dumps(data, indent=1))
        written[split] = {"images": images, "poses": poses, "json": data}
    return written


def make_llff(root: Path, poses_llff: np.ndarray, bounds: np.ndarray, hwf: tuple[float, float, float], folders: dict[str, tuple[int, int]]) -> dict:
    """poses_bounds.npy from (N, 3, 4) LLFF-axis poses + image folders {name: (w, h)} of RGB PNGs."""
    n = len(poses_llff)
    h, w, f = hwf
    rows = np.concatenate([poses_llff, np.tile(np.array([[h], [w], [f]]), (n, 1, 1))], axis=2).reshape(n, 15)
    np.save(root / "poses_bounds.npy", np.concatenate([rows, bounds], axis=1))
    images = {}
    for name, (fw, fh) in folders.items():
        images[name] = [pattern(fh, fw, 3, 100 + i) for i in range(n)]
        for i, img in enumerate(images[name]):
            write_png(root / name / f"IMG_{i:04d}.png", img)
    return images


# ----------------------------------------------------------------------------- COLMAP

COLMAP_MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5, "FOV": 7}


def rotation_to_qvec(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        q = np.zeros(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def opengl_c2w_to_colmap(c2w_gl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(qvec, tvec) of COLMAP's world-to-camera (OpenCV axes) for an OpenGL camera-to-world."""
    c2w_cv = c2w_gl.copy()
    c2w_cv[:3, 1:3] *= -1
    w2c = np.linalg.inv(c2w_cv)
    return rotation_to_qvec(w2c[:3, :3]), w2c[:3, 3]


def write_colmap(
    folder: Path,
    cameras: list[tuple[int, str, int, int, list[float]]],
    images: list[tuple[int, np.ndarray, np.ndarray, int, str, list[tuple[float, float, int]]]],
    points: list[tuple[int, np.ndarray, list[tuple[int, int]]]] | None,
    binary: bool,
) -> None:
    """cameras / images / points3D in COLMAP's .bin or .txt format.

    cameras: (id, model, width, height, params); images: (id, qvec, tvec, camera_id, name,
    [(x, y, point3D_id)]); points: (id, xyz, [(image_id, point2D_idx)]).
    """
    folder.mkdir(parents=True, exist_ok=True)
    if binary:
        out = struct.pack("<Q", len(cameras))
        for cid, model, w, h, params in cameras:
            out += struct.pack("<iiQQ", cid, COLMAP_MODEL_IDS.get(model, 99), w, h) + struct.pack(f"<{len(params)}d", *params)
        (folder / "cameras.bin").write_bytes(out)
        out = struct.pack("<Q", len(images))
        for iid, q, t, cid, name, pts in images:
            out += struct.pack("<i4d3di", iid, *q, *t, cid) + name.encode() + b"\0" + struct.pack("<Q", len(pts))
            for x, y, pid in pts:
                out += struct.pack("<ddq", x, y, pid)
        (folder / "images.bin").write_bytes(out)
        if points is not None:
            out = struct.pack("<Q", len(points))
            for pid, xyz, track in points:
                out += struct.pack("<Q3d3BdQ", pid, *xyz, 128, 64, 32, 0.5, len(track))
                for iid, idx in track:
                    out += struct.pack("<ii", iid, idx)
            (folder / "points3D.bin").write_bytes(out)
        return
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    lines += [f"{cid} {model} {w} {h} " + " ".join(repr(float(p)) for p in params) for cid, model, w, h, params in cameras]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", f"# Number of images: {len(images)}"]
    for iid, q, t, cid, name, pts in images:
        lines.append(f"{iid} " + " ".join(repr(float(v)) for v in (*q, *t)) + f" {cid} {name}")
        lines.append(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in pts))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    if points is not None:
        lines = ["# 3D point list with one line of data per point:"]
        for pid, xyz, track in points:
            lines.append(f"{pid} " + " ".join(repr(float(v)) for v in xyz) + " 128 64 32 0.5 " + " ".join(f"{i} {j}" for i, j in track))
        (folder / "points3D.txt").write_text("\n".join(lines) + "\n")
