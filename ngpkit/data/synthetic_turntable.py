"""The synthetic turntable layout (`ngp data synth --layout turntable`): the textured synthetic
subject (`ngpkit.data.synthetic`, textured) turning on a turntable in front of a fixed camera,
written as LLFF (poses_bounds.npy + images/) with the poses of the camera relative to the subject,
as structure from motion should recover them.

In the subject's frame the camera goes once round it on a ring of CAMERA_DISTANCE at
ELEVATION_DEGREES above its centre, one view every 360 / views degrees; what is behind the
subject, a textured backdrop, stays fixed to the camera, so it is the same in every image (a
room behind a turntable). Views 0, 8, 16, ... are the LLFF reader's test split.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.cameras.poses import look_at
from ngpkit.data import synthetic
from ngpkit.data.synthetic_layouts import opengl_to_llff

CAMERA_DISTANCE = 3.0  # the subject (within about 1.1 of its centre) fills most of the frame
ELEVATION_DEGREES = 20.0
BACKDROP_DEPTH = 8.0  # the backdrop: a plane this far in front of the camera, well behind the subject
BACKDROP_CELL = 4.0  # its noise cell scale: coarser than the subject's, as a room behind a subject is
SUBJECT_CELL = 0.4  # the subject's extra noise cell scale (finer than the albedo noise: more SIFT blobs)
SKY = 40.0  # rays that miss the subject end on a sphere this far, then take the backdrop's colour


def turntable_poses(views: int) -> np.ndarray:
    """Camera-to-world (views, 4, 4), OpenGL axes, z up, in the subject's frame: a ring at
    ELEVATION_DEGREES, equal steps of azimuth, each camera looking at the subject's centre."""
    elevation = math.radians(ELEVATION_DEGREES)
    azim = 2.0 * math.pi * np.arange(views) / views
    ring, height = CAMERA_DISTANCE * math.cos(elevation), CAMERA_DISTANCE * math.sin(elevation)
    eyes = np.stack([ring * np.cos(azim), ring * np.sin(azim), np.full(views, height)], axis=-1)
    return np.stack([look_at(eye, np.zeros(3), (0.0, 0.0, 1.0)) for eye in eyes])


def render_turntable(c2w: np.ndarray, res: int, focal: float, supersample: int = 1) -> np.ndarray:
    """uint8 RGB [res, res, 3]: the textured subject seen from `c2w`, the camera-fixed backdrop
    behind it."""
    grid = (np.arange(supersample) + 0.5) / supersample
    cols, rows = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64))
    total = np.zeros((res * res, 3))
    for oy in grid:
        for ox in grid:
            x = (cols + ox - 0.5 * res) / focal
            y = (rows + oy - 0.5 * res) / focal
            d_cam = np.stack([x, -y, -np.ones_like(x)], axis=-1).reshape(-1, 3)
            dirs = d_cam @ c2w[:3, :3].T
            origins = np.broadcast_to(c2w[:3, 3], dirs.shape)
            t, _, rgb, _ = synthetic.trace(origins, dirs, textured=True, sky=SKY)
            behind = t > 0.5 * SKY  # missed the subject
            on = ~behind  # a second, coarser noise on the subject: blobs that SIFT finds at a few hundred pixels
            surface = origins[on] + t[on, None] * dirs[on] / np.linalg.norm(dirs[on], axis=-1, keepdims=True)
            rgb[on] = np.clip(rgb[on] * (0.35 + 1.3 * synthetic.texture(surface, SUBJECT_CELL)), 0.0, 1.0)
            backdrop = d_cam[behind] * BACKDROP_DEPTH  # points on the plane z = -BACKDROP_DEPTH (camera frame)
            rgb[behind] = 0.25 + 0.5 * synthetic.texture(backdrop, BACKDROP_CELL)
            total += rgb
    rgb = total / supersample**2
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(res, res, 3)


def write_turntable(out: Path, res: int, views: int) -> None:
    """Render every view into `out`/images/image_NNN.png and write `out`/poses_bounds.npy (the
    camera in the subject's frame; near/far from the subject's bounding sphere)."""
    focal = 0.5 * res / math.tan(0.5 * synthetic.CAMERA_ANGLE_X)
    (out / "images").mkdir()
    rows = []
    for k, c2w in enumerate(turntable_poses(views)):
        rgb = render_turntable(c2w, res, focal)
        Image.fromarray(rgb, "RGB").save(out / "images" / f"image_{k:03d}.png")
        hwf = np.array([[res], [res], [focal]], dtype=np.float64)
        bounds = [0.5 * CAMERA_DISTANCE, 1.5 * CAMERA_DISTANCE]
        rows.append(np.concatenate([np.concatenate([opengl_to_llff(c2w[None])[0], hwf], axis=1).ravel(), bounds]))
    np.save(out / "poses_bounds.npy", np.stack(rows))
