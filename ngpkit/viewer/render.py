"""One viewer frame through the radiance query protocol, in bands of rows.

Each band is one `task.render_camera` call on a camera cropped to those rows (the same rays as
the full frame), taken under the step lock, so while training a band waits at most one optimizer
step and a step waits at most one band. Between bands the frame can be abandoned (the client moved
the camera or went away): the cost of a frame nobody wants is at most one band. While training,
the bands of one frame may come from consecutive steps.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ngpkit.cameras import CameraRig, Cameras
from ngpkit.cameras.paths import path_bounds
from ngpkit.viewer.camera import View

OUTPUTS = ("rgb", "depth", "opacity")
BAND_RAYS = 16384  # rays per band: bounds how long the render holds the step lock


@dataclass
class Frame:
    """A finished frame as sent to a client."""

    image: np.ndarray  # (H, W, 3) uint8
    view: View
    output: str
    seconds: float
    full: bool = True  # False for a preview sent while the camera moved


def band_cameras(cameras: Cameras, y0: int, y1: int) -> Cameras:
    """Camera 0 of `cameras` cropped to rows y0..y1 (same rays: the principal point moves up)."""
    return Cameras.create(cameras.c2w[0].numpy(), float(cameras.fx[0]), float(cameras.fy[0]), float(cameras.cx[0]),
                          float(cameras.cy[0]) - y0, int(cameras.width[0]), y1 - y0)


def render_view(task, rig: CameraRig, view: View, width: int, height: int, output: str = "rgb", lock=None,
                abandoned: Callable[[], bool] = lambda: False, band_rays: int = BAND_RAYS) -> Frame | None:
    """Render `view` at width x height as `output` (rgb | depth | opacity); None when `abandoned()`
    turned true between two bands."""
    from ngpkit.imsave import DepthColors, frame_images, to_uint8

    if output not in OUTPUTS:
        raise ValueError(f"output must be one of {', '.join(OUTPUTS)}")
    t0 = time.perf_counter()
    cameras = view.cameras(width, height)
    near, far = path_bounds(rig, cameras)
    rows = max(1, band_rays // width)
    parts: dict[str, list[np.ndarray]] = {"rgb": [], "depth": [], "opacity": []}
    for y0 in range(0, height, rows):
        if abandoned():
            return None
        band = band_cameras(cameras, y0, min(height, y0 + rows))
        with lock if lock is not None else contextlib.nullcontext():
            out = task.render_camera(band, 0, float(near[0]), float(far[0]))
        for key in parts:
            parts[key].append(np.asarray(out[key]))
    whole = {key: np.concatenate(value, axis=0) for key, value in parts.items()}
    image = to_uint8(frame_images(whole, [output], DepthColors())[output])
    return Frame(image=image, view=view, output=output, seconds=time.perf_counter() - t0)
