"""The synthetic handheld layout (`ngp data synth --layout handheld`): the synthetic subject
(`ngpkit.data.synthetic`) in front of a textured wall inside a textured room, photographed from a
handheld arc close to it, written as an instant-ngp transforms.json (aabb_scale 4) as phone
captures such as instant-ngp's fox come: the scene kind (unbounded) comes from the cameras.

Proportions follow the fox: the cameras stand CAMERA_DISTANCE (about 3x the subject's radius)
from the subject, on an arc of ARC_DEGREES about the wall's normal with a handheld wobble in
height and aim; the wall is WALL_Y behind the subject's centre, the room a sphere of ROOM_RADIUS
about it (every ray ends on a surface: opaque RGB). The file maps the subject's frame into the
scene frame with scale SCALE and offset 0.5, so the subject's cube is about the unit cube, and
everything lies within aabb_scale 4 of it. Views 0, 8, 16, ... are the reader's held-out views.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.cameras.poses import look_at
from ngpkit.data import synthetic

CAMERA_DISTANCE = 3.2  # camera centres from the subject's centre (subject radius about 1.1)
ARC_DEGREES = 110.0  # the arc's span of azimuths, centred on the wall's normal
WALL_Y = 1.6  # the wall plane y = WALL_Y faces the cameras (which stand at negative y)
ROOM_RADIUS = 6.0  # the room: a textured sphere about the subject
WALL_CELL, ROOM_CELL = 1.0, 2.0  # texture cell scales of the wall and the room
SCALE = 0.25  # subject frame -> scene frame: x * SCALE + 0.5 (the room's radius becomes 1.5)
AABB_SCALE = 4
FOCAL_FACTOR = 1.1  # focal length in units of the image width (a phone's main camera: about 1.1-1.3)


def handheld_poses(views: int, seed: int = 0) -> np.ndarray:
    """Camera-to-world (views, 4, 4), OpenGL axes, z up: an arc of azimuths about -y at
    CAMERA_DISTANCE, heights and aim wobbling as a hand does (from `seed`)."""
    rng = np.random.default_rng([seed, 3])
    u = (np.arange(views) + 0.5) / views
    azim = np.deg2rad(ARC_DEGREES) * (u - 0.5)
    height = 0.25 + 0.45 * np.sin(2.0 * math.pi * 1.5 * u + rng.uniform(0, 2 * math.pi))
    ring = CAMERA_DISTANCE * np.cos(np.arcsin(height / CAMERA_DISTANCE))
    eyes = np.stack([ring * np.sin(azim), -ring * np.cos(azim), height], axis=-1)
    targets = rng.normal(0.0, 0.15, size=(views, 3))
    return np.stack([look_at(eye, target, (0.0, 0.0, 1.0)) for eye, target in zip(eyes, targets)])


def trace_handheld(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Colour [N, 3] of rays [N, 3] (unit directions) from inside the room: the nearest of the
    subject (shaded as `synthetic.trace` shades it), the wall and the room's textured sphere."""
    t, _, rgb, _ = synthetic.trace(origins, dirs, sky=ROOM_RADIUS, sky_feature=ROOM_RADIUS / ROOM_CELL)
    with np.errstate(divide="ignore"):
        t_wall = np.where(dirs[:, 1] > 1e-9, (WALL_Y - origins[:, 1]) / np.maximum(dirs[:, 1], 1e-9), np.inf)
    wall = t_wall < t
    if wall.any():
        p = origins[wall] + t_wall[wall, None] * dirs[wall]
        rgb[wall] = 0.12 + 0.8 * synthetic.texture(p, WALL_CELL)
    return rgb


def render_handheld(c2w: np.ndarray, width: int, height: int, focal: float, supersample: int = 2) -> np.ndarray:
    """uint8 RGB [height, width, 3] of one view, supersample^2 rays per pixel."""
    grid = (np.arange(supersample) + 0.5) / supersample
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    total = np.zeros((height * width, 3))
    for oy in grid:
        for ox in grid:
            d_cam = np.stack([(cols + ox - 0.5 * width) / focal, -(rows + oy - 0.5 * height) / focal,
                              -np.ones_like(cols)], axis=-1).reshape(-1, 3)
            d = d_cam @ c2w[:3, :3].T
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            total += trace_handheld(np.broadcast_to(c2w[:3, 3], d.shape).copy(), d)
    rgb = total / supersample**2
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(height, width, 3)


def write_handheld(out: Path, res: int, views: int, seed: int) -> None:
    """Render every view into `out`/images/NNNN.png (portrait, res wide and 16/9 res high, as a
    phone holds it) and write `out`/transforms.json."""
    width, height = res, max(1, round(res * 16 / 9))
    focal = FOCAL_FACTOR * width
    (out / "images").mkdir()
    frames = []
    for k, c2w in enumerate(handheld_poses(views, seed)):
        name = f"images/{k:04d}.png"
        Image.fromarray(render_handheld(c2w, width, height, focal), "RGB").save(out / name)
        frames.append({"file_path": name, "transform_matrix": c2w.tolist()})
    meta = {"fl_x": focal, "fl_y": focal, "cx": 0.5 * width, "cy": 0.5 * height, "w": width, "h": height,
            "aabb_scale": AABB_SCALE, "scale": SCALE, "offset": [0.5, 0.5, 0.5], "frames": frames}
    (out / "transforms.json").write_text(json.dumps(meta, indent=1))
