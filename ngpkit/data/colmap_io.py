"""Parsers for COLMAP sparse models (cameras, images, points3D) in the .txt and .bin formats.

Binary layout (little endian), per COLMAP's documentation:
  cameras.bin  u64 count; per camera: i32 id, i32 model_id, u64 width, u64 height, f64 params[k]
  images.bin   u64 count; per image: i32 id, f64 qw qx qy qz, f64 tx ty tz, i32 camera_id,
               NUL-terminated name, u64 n2d, n2d x (f64 x, f64 y, i64 point3D_id)
  points3D.bin u64 count; per point: u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 track_len,
               track_len x (i32 image_id, i32 point2D_idx)
Text files hold the same fields, one record per line ('#' starts a comment); images.txt has two
lines per image, the second listing its 2D points (and may be empty).
Any malformed or truncated record raises DatasetError naming the file and the record.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ngpkit.errors import DatasetError

# COLMAP model id -> (name, number of parameters).
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
PARAM_COUNT = {name: count for name, count in CAMERA_MODELS.values()}


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # (4,) w x y z, world-to-camera rotation
    tvec: np.ndarray  # (3,) world-to-camera translation
    camera_id: int
    name: str
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # -1 = none


@dataclass
class ColmapPoints:
    ids: np.ndarray  # (M,) int64
    xyz: np.ndarray  # (M, 3) float64


class _Reader:
    """Sequential little-endian reads over a byte buffer; running off the end is a DatasetError."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from None
        self.pos = 0

    def read(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise DatasetError(f"{self.path}: truncated at byte {self.pos} (file has {len(self.data)} bytes)")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        if count < 0 or self.pos + size > len(self.data):
            raise DatasetError(f"{self.path}: truncated at byte {self.pos} (file has {len(self.data)} bytes)")
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise DatasetError(f"{self.path}: truncated image name at byte {self.pos}")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        return raw.decode("utf-8", errors="replace")


def _text_records(path: Path) -> list[tuple[int, str]]:
    """(line number, line) for every non-comment line; blank lines are kept (images.txt needs them)."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return [(i + 1, line.strip()) for i, line in enumerate(lines) if not line.lstrip().startswith("#")]


def _numbers(path: Path, lineno: int, tokens: list[str], kind=float) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise DatasetError(f"{path}: line {lineno}: expected numbers, got {' '.join(tokens)!r}") from None


def read_cameras(path: Path) -> dict[int, ColmapCamera]:
    """cameras.txt or cameras.bin -> camera id -> ColmapCamera (model names as in COLMAP)."""
    cameras = {}
    if path.suffix == ".bin":
        r = _Reader(path)
        (count,) = r.read("Q")
        for _ in range(count):
            cam_id, model_id, width, height = r.read("iiQQ")
            if model_id not in CAMERA_MODELS:
                raise DatasetError(f"{path}: camera {cam_id}: unknown camera model id {model_id}")
            name, k = CAMERA_MODELS[model_id]
            cameras[cam_id] = ColmapCamera(cam_id, name, int(width), int(height), np.array(r.read("d" * k)))
        return cameras
    for lineno, line in _text_records(path):
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 4:
            raise DatasetError(f"{path}: line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        cam_id, width, height = _numbers(path, lineno, [tokens[0], tokens[2], tokens[3]], int)
        model = tokens[1]
        if model not in PARAM_COUNT:
            raise DatasetError(f"{path}: line {lineno}: camera {cam_id}: unknown camera model '{model}'")
        params = _numbers(path, lineno, tokens[4:])
        if len(params) != PARAM_COUNT[model]:
            raise DatasetError(
                f"{path}: line {lineno}: camera {cam_id}: model {model} takes {PARAM_COUNT[model]} parameters, got {len(params)}"
            )
        cameras[cam_id] = ColmapCamera(cam_id, model, width, height, np.array(params))
    return cameras


def read_images(path: Path) -> dict[int, ColmapImage]:
    """images.txt or images.bin -> image id -> ColmapImage."""
    images = {}
    if path.suffix == ".bin":
        r = _Reader(path)
        (count,) = r.read("Q")
        point_dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        for _ in range(count):
            values = r.read("idddddddi")
            name = r.cstring()
            (n2d,) = r.read("Q")
            pts = r.array(point_dtype, n2d)
            images[values[0]] = ColmapImage(
                values[0], np.array(values[1:5]), np.array(values[5:8]), values[8], name, pts["id"].astype(np.int64)
            )
        return images
    records = _text_records(path)
    i = 0
    while i < len(records):
        lineno, line = records[i]
        if not line:  # blank line between records (or at the end)
            i += 1
            continue
        tokens = line.split()
        if len(tokens) < 10:
            raise DatasetError(f"{path}: line {lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        image_id, camera_id = _numbers(path, lineno, [tokens[0], tokens[8]], int)
        q_t = _numbers(path, lineno, tokens[1:8])
        name = " ".join(tokens[9:])
        points = records[i + 1][1].split() if i + 1 < len(records) else []
        if len(points) % 3:
            raise DatasetError(f"{path}: line {records[i + 1][0]}: image '{name}': 2D points must be X Y POINT3D_ID triples")
        ids = np.array(_numbers(path, lineno + 1, points[2::3], lambda t: int(float(t))), dtype=np.int64)
        images[image_id] = ColmapImage(image_id, np.array(q_t[:4]), np.array(q_t[4:]), camera_id, name, ids)
        i += 2
    return images


def read_points3d(path: Path) -> ColmapPoints:
    """points3D.txt or points3D.bin -> ids and positions (colours, errors and tracks skipped)."""
    ids, xyz = [], []
    if path.suffix == ".bin":
        r = _Reader(path)
        (count,) = r.read("Q")
        for _ in range(count):
            values = r.read("QdddBBBdQ")
            r.array(np.dtype("<i4"), 2 * values[8])
            ids.append(values[0])
            xyz.append(values[1:4])
    else:
        for lineno, line in _text_records(path):
            if not line:
                continue
            tokens = line.split()
            if len(tokens) < 8:
                raise DatasetError(f"{path}: line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK[]")
            ids.append(_numbers(path, lineno, tokens[:1], int)[0])
            xyz.append(_numbers(path, lineno, tokens[1:4]))
    return ColmapPoints(np.array(ids, dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3))


def model_file(folder: Path, stem: str) -> Path | None:
    """folder/stem.bin, else folder/stem.txt, else None."""
    for suffix in (".bin", ".txt"):
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    return None
