"""The viewer's cameras and frames: viser <-> ngpkit poses, every bad camera value refused with a
message, frames rendered in bands equal to one full render, and an abandoned frame stopping
between bands with the step lock released."""

from __future__ import annotations

import math

import numpy as np
import pytest
from tiny_run import make_tiny_run

from ngpkit.cameras.paths import path_bounds
from ngpkit.runs import open_run
from ngpkit.viewer.camera import MAX_SIDE, MIN_SIDE, View, ViewError, view_from_client, viser_pose
from ngpkit.viewer.lock import FairLock
from ngpkit.viewer.render import render_view


@pytest.fixture(scope="module")
def opened(tmp_path_factory):
    return open_run(make_tiny_run(tmp_path_factory.mktemp("viewer-render")))


def test_viser_pose_round_trip_and_axes():
    from scipy.spatial.transform import Rotation

    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [20, -35, 110], degrees=True).as_matrix()
    c2w[:3, 3] = [0.3, -1.2, 2.5]
    wxyz, position = viser_pose(c2w)
    view = view_from_client(wxyz, position, math.radians(40.0), 320, 240)
    np.testing.assert_allclose(view.c2w, c2w, atol=1e-9)
    assert view.fov_y_deg == pytest.approx(40.0) and view.aspect == pytest.approx(4 / 3)
    # viser's identity camera looks along +z with -y up (OpenCV): in OpenGL axes -z is +z, +y is -y
    ident = view_from_client([1, 0, 0, 0], [0, 0, 0], 1.0, 10, 10).c2w
    np.testing.assert_allclose(-ident[:3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(ident[:3, 1], [0, -1, 0], atol=1e-12)
    # an unnormalised quaternion is the same rotation
    np.testing.assert_allclose(view_from_client(3 * wxyz, position, 0.7, 8, 8).c2w, view.c2w, atol=1e-9)


@pytest.mark.parametrize("wxyz, position, fov, w, h, message", [
    ([float("nan"), 0, 0, 1], [0, 0, 0], 1.0, 10, 10, "orientation must be 4 finite"),
    ([0, 0, 0, 0], [0, 0, 0], 1.0, 10, 10, "zero quaternion"),
    ([1, 0, 0], [0, 0, 0], 1.0, 10, 10, "orientation must be 4"),
    ("abc", [0, 0, 0], 1.0, 10, 10, "orientation must be 4"),
    ([1, 0, 0, 0], [0, float("inf"), 0], 1.0, 10, 10, "position must be 3 finite"),
    ([1, 0, 0, 0], [1e300, 0, 0], 1.0, 10, 10, "position beyond"),
    ([1, 0, 0, 0], [0, 0, 0], 0.0, 10, 10, "field of view"),
    ([1, 0, 0, 0], [0, 0, 0], 3.2, 10, 10, "field of view"),
    ([1, 0, 0, 0], [0, 0, 0], float("nan"), 10, 10, "field of view must be 1 finite"),
    ([1, 0, 0, 0], [0, 0, 0], 1.0, 0, 10, "canvas size must be positive"),
    ([1, 0, 0, 0], [0, 0, 0], 1.0, 10000, 10, "aspect"),
    ([1, 0, 0, 0], [0, 0, 0], 1.0, None, 10, "canvas size must be 2 finite"),
])
def test_bad_cameras_are_refused_with_a_reason(wxyz, position, fov, w, h, message):
    with pytest.raises(ViewError, match=message):
        view_from_client(wxyz, position, fov, w, h)


def test_frame_size_keeps_the_aspect_within_the_caps():
    wide, tall = View(np.eye(4), 50.0, 16 / 9), View(np.eye(4), 50.0, 0.5)
    assert wide.size(320) == (320, 180) and tall.size(320) == (160, 320)
    assert wide.size(10**9)[0] == MAX_SIDE and wide.size(-5)[0] == MIN_SIDE  # a request cannot exceed the cap


def test_bands_render_the_same_frame_as_one_call(opened):
    task, rig = opened.task, opened.scene.rig()
    view = View(rig.c2w()[1], rig.reference_fov_y(), 4 / 3)
    frame = render_view(task, rig, view, 32, 24, "rgb", band_rays=100)  # 3 rows per band: 8 bands
    cams = view.cameras(32, 24)
    near, far = path_bounds(rig, cams)
    whole = task.render_camera(cams, 0, float(near[0]), float(far[0]))
    from ngpkit.imsave import to_uint8

    assert frame.image.shape == (24, 32, 3) and frame.image.dtype == np.uint8
    assert np.abs(frame.image.astype(int) - to_uint8(whole["rgb"]).astype(int)).max() <= 1
    depth = render_view(task, rig, view, 32, 24, "depth", band_rays=100).image
    opacity = render_view(task, rig, view, 32, 24, "opacity", band_rays=100).image
    assert np.abs(depth.astype(int) - frame.image).mean() > 1 and np.abs(opacity.astype(int) - frame.image).mean() > 1
    with pytest.raises(ValueError, match="output must be one of"):
        render_view(task, rig, view, 8, 8, "normals")


class CountingTask:
    """Stands in for a radiance task: counts render calls and checks the lock is held during each."""

    def __init__(self, lock):
        self.lock, self.calls = lock, 0

    def render_camera(self, cameras, index, near, far):
        assert self.lock.held
        self.calls += 1
        h, w = int(cameras.height[index]), int(cameras.width[index])
        return {"rgb": np.full((h, w, 3), 0.5, np.float32), "depth": np.ones((h, w), np.float32),
                "opacity": np.ones((h, w), np.float32)}


class TrackingLock:
    def __init__(self):
        self.inner, self.held, self.entered = FairLock(), False, 0

    def __enter__(self):
        self.inner.acquire()
        self.held, self.entered = True, self.entered + 1

    def __exit__(self, *exc):
        self.held = False
        self.inner.release()


def test_an_abandoned_frame_stops_between_bands_and_releases_the_lock(opened):
    rig = opened.scene.rig()
    lock = TrackingLock()
    task = CountingTask(lock)
    view = View(rig.c2w()[0], rig.reference_fov_y(), 1.0)
    done = render_view(task, rig, view, 64, 64, band_rays=64 * 8, lock=lock)  # 8 rows per band
    assert done is not None and task.calls == 8 and lock.entered == 8  # the lock is taken band by band
    task.calls = 0
    stop_after = 3
    frame = render_view(task, rig, view, 64, 64, band_rays=64 * 8, lock=lock, abandoned=lambda: task.calls >= stop_after)
    assert frame is None and task.calls == stop_after  # no band after the client gave up
    assert not lock.held and lock.inner.waiting == 0
