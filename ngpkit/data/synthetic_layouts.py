"""Synthetic real-capture layouts: the synthetic subject (`ngpkit.data.synthetic`) in front of a far
textured sky, with the cameras of a forward-facing (LLFF) or a 360° capture, written as LLFF
(poses_bounds.npy + images/), so the scene kind comes from the camera layout alone
(`ngpkit.data.kinds.detect_kind`), as for real captures.

- "forward-facing": every camera has the same orientation, looking along +y at the subject from
  about CAMERA_DISTANCE away; the centres lie on a Fibonacci disc of radius FORWARD_SPREAD in
  the image plane (LLFF's hand-held grid);
- "360": cameras on a sphere of radius CAMERA_DISTANCE around the subject (heights mostly above
  it, as `synthetic.camera_poses`), looking at it.

The subject lies within about 1.1 of the origin; every other ray ends on an opaque sky sphere of
radius SKY_RADIUS about the origin (several times farther than the subject), textured with the
multi-octave value noise, its cells growing with the radius: four times coarser in the 360 layout,
whose views each see their own part of a whole sphere of sky (at 32 px and 64 views the default
texture is not learnable from the few views that see each part of it: 15.0 dB on held-out views
against 20.4 with the coarser one). Images are opaque RGB
(2x2 supersampled). Per-view near/far bounds are 0.8x the nearest and 1.2x the farthest ray
distance of the view's pixel centres, as COLMAP-derived LLFF bounds enclose the scene's points.
Views 0, 8, 16, ... are the LLFF reader's test split.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.data import synthetic

LAYOUTS = ("object", "forward-facing", "360", "handheld", "turntable")  # handheld, turntable: their own modules
CAMERA_DISTANCE = synthetic.CAMERA_RADIUS  # camera centres from the subject's centre
FORWARD_SPREAD = 0.6  # forward-facing: radius of the disc the camera centres lie on
SKY_RADIUS = 16.0  # the sky sphere: about 15x the subject's radius, 4x the cameras' distance
SKY_FEATURES = {"forward-facing": synthetic.SKY_FEATURE, "360": synthetic.SKY_FEATURE / 4}  # see the docstring


def forward_facing_poses(views: int, seed: int = 0) -> np.ndarray:
    """Camera-to-world (views, 4, 4), OpenGL axes, z up: one orientation (looking along +y), centres
    at y = -CAMERA_DISTANCE on a Fibonacci disc of radius FORWARD_SPREAD in x and z (its starting
    angle from `seed`)."""
    rng = np.random.default_rng([seed, 2])
    phase = rng.uniform(0.0, 2.0 * math.pi)
    i = np.arange(views) + 0.5
    r = FORWARD_SPREAD * np.sqrt(i / views)
    angle = phase + i * math.pi * (3.0 - math.sqrt(5.0))
    c2w = np.tile(np.eye(4), (views, 1, 1))
    c2w[:, :3, 0] = (1.0, 0.0, 0.0)  # right
    c2w[:, :3, 1] = (0.0, 0.0, 1.0)  # up
    c2w[:, :3, 2] = (0.0, -1.0, 0.0)  # back: the camera looks along +y
    c2w[:, 0, 3] = r * np.cos(angle)
    c2w[:, 1, 3] = -CAMERA_DISTANCE
    c2w[:, 2, 3] = r * np.sin(angle)
    return c2w


def layout_poses(layout: str, views: int, seed: int = 0) -> np.ndarray:
    """The cameras of a layout (see the module docstring)."""
    if layout == "forward-facing":
        return forward_facing_poses(views, seed)
    return synthetic.camera_poses(views, seed, radius=CAMERA_DISTANCE)


def opengl_to_llff(c2w: np.ndarray) -> np.ndarray:
    """(N, 4, 4) OpenGL camera-to-world -> (N, 3, 4) with LLFF's (down, right, back) columns
    (the inverse of `ngpkit.data.llff.llff_to_opengl`)."""
    right, up, back, t = (c2w[:, :3, k] for k in range(4))
    return np.stack([-up, right, back, t], axis=2)


def write_llff_layout(out: Path, layout: str, res: int, views: int, seed: int, textured: bool) -> None:
    """Render every view of `layout` into `out`/images/image_NNN.png and write `out`/poses_bounds.npy."""
    poses = layout_poses(layout, views, seed)
    focal = 0.5 * res / math.tan(0.5 * synthetic.CAMERA_ANGLE_X)
    (out / "images").mkdir()
    rows = []
    for k, c2w in enumerate(poses):
        rgba, depth = synthetic.render_view(c2w, res, textured=textured, sky=SKY_RADIUS,
                                             sky_feature=SKY_FEATURES[layout])
        Image.fromarray(rgba[..., :3], "RGB").save(out / "images" / f"image_{k:03d}.png")
        hwf = np.array([[res], [res], [focal]], dtype=np.float64)
        bounds = [0.8 * float(depth.min()), 1.2 * float(depth.max())]
        rows.append(np.concatenate([np.concatenate([opengl_to_llff(c2w[None])[0], hwf], axis=1).ravel(), bounds]))
    np.save(out / "poses_bounds.npy", np.stack(rows))
