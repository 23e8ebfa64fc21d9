"""The viewer's render thread with stand-in clients: a preview then a full frame per camera, full
frames abandoned when the camera moves or the client leaves, refresh only when the model changed,
and bad cameras / failed renders told to the client once (one log line) without stopping the thread."""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest
from viewer_support import StandInTask, make_rig, wait

from ngpkit.viewer.camera import ViewError, viser_pose
from ngpkit.viewer.worker import RenderWorker


class FakeClient:
    def __init__(self):
        self.images, self.notes = [], []
        self.scene = self

    def set_background_image(self, image, format="jpeg", jpeg_quality=None):
        self.images.append(np.array(image))

    def add_notification(self, title, body, **kwargs):
        self.notes.append(body)


class FakeClock:
    """The worker's clock: still unless a test moves it."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def camera_of(rig, k=0):
    wxyz, position = viser_pose(rig.c2w()[k])
    return wxyz, position, math.radians(50.0)


@pytest.fixture
def setup():
    rig = make_rig()
    made = []

    def build(task, max_side: int | None = None, client_id: int | None = None, camera: int = 0, **kwargs):
        """A started worker (with `max_side`); with `client_id`, a client whose camera is `camera`."""
        worker = RenderWorker(task, rig, **kwargs)
        worker.start()
        made.append(worker)
        if max_side is not None:
            worker.update_settings(max_side=max_side)
        if client_id is None:
            return worker
        client = FakeClient()
        worker.add_client(client_id, client)
        worker.camera_moved(client_id, *camera_of(rig, camera), 100, 100)
        return worker, client

    yield rig, build
    for worker in made:
        worker.stop()


def test_preview_first_then_the_full_frame(setup):
    rig, build = setup
    clock = FakeClock()
    worker = build(StandInTask(), settle=0.2, clock=clock)
    worker.update_settings(max_side=64, preview_scale=0.25)
    client = FakeClient()
    worker.add_client(1, client)
    worker.camera_moved(1, *camera_of(rig), 200, 100)
    worker.wait_idle()
    assert [image.shape for image in client.images] == [(8, 16, 3)]  # the preview, at once; the camera not yet still
    clock.now = 0.2  # still for `settle`
    worker.wait_idle()
    assert [image.shape for image in client.images] == [(8, 16, 3), (32, 64, 3)]  # then the full frame
    clock.now = 60.0
    worker.wait_idle()
    assert len(client.images) == 2  # the model does not change: nothing more to render
    assert [f.full for f in worker.frames_of(1)] == [False, True]


def test_a_full_frame_gives_way_to_a_newer_camera(setup):
    rig, build = setup
    task = StandInTask(on_call=lambda n: n == 3 and worker.camera_moved(1, *camera_of(rig, 3), 100, 100))
    worker = build(task, 256, settle=0.0, band_rays=256 * 4, clock=FakeClock())  # full frames: 64 bands of 4 rows
    client = FakeClient()
    worker.add_client(1, client)
    worker.camera_moved(1, *camera_of(rig, 0), 100, 100)
    worker.wait_idle()
    assert worker.frames_abandoned == 1  # the camera moved during the third band
    assert len(task.calls) == 3 + 64  # the first full frame stopped after that band; the new one ran to its end
    assert len(client.images) == 1
    shown = worker.frames_of(1)[-1]
    np.testing.assert_allclose(shown.view.c2w, rig.c2w()[3], atol=1e-6)


def test_a_client_that_leaves_abandons_its_frame(setup):
    rig, build = setup
    task = StandInTask(on_call=lambda n: n == 2 and worker.remove_client(7))
    worker = build(task, 256, settle=0.0, band_rays=256 * 4, clock=FakeClock())
    client = FakeClient()
    worker.add_client(7, client)
    worker.camera_moved(7, *camera_of(rig, 0), 100, 100)
    worker.wait_idle()
    assert len(task.calls) == 2 and client.images == [] and worker.frames_abandoned == 1  # no band after it left


def test_refresh_only_when_the_model_took_steps(setup):
    rig, build = setup
    step, clock = [0], FakeClock()
    worker, client = build(StandInTask(), 32, 1, settle=0.0, refresh=0.2, model_step=lambda: step[0], clock=clock)
    worker.wait_idle()
    assert len(client.images) == 1
    clock.now = 0.6  # past `refresh`, but the model took no step
    worker.wait_idle()
    assert len(client.images) == 1
    step[0] = 5  # training moved on
    worker.wait_idle()
    assert len(client.images) == 2


def test_bad_cameras_and_failed_renders_are_told_once(setup, caplog):
    rig, build = setup
    worker = build(StandInTask(), settle=0.0)
    worker.update_settings(max_side=32)
    client = FakeClient()
    worker.add_client(1, client)
    caplog.set_level(logging.WARNING, logger="ngpkit.viewer")
    for _ in range(5):
        worker.camera_moved(1, [float("nan"), 0, 0, 1], [0, 0, 4], 1.0, 100, 100)
    assert client.notes == ["camera orientation must be 4 finite numbers"]
    assert sum("orientation" in r.getMessage() for r in caplog.records) == 1
    worker.camera_moved(1, *camera_of(rig), 100, 100)  # a good camera still renders
    wait(lambda: len(client.images) >= 1, what="a frame after the bad cameras")

    failing, other = build(StandInTask(fail=True), None, 2, settle=0.0)
    wait(lambda: other.notes, what="the failure message")
    assert other.notes == ["render failed: the field is on fire"] and other.images == []
    assert failing._thread.is_alive() and threading.active_count() > 1


def test_settings_are_checked(setup):
    rig, build = setup
    worker = build(StandInTask())
    with pytest.raises(ViewError, match="output must be one of"):
        worker.update_settings(output="normals")
    with pytest.raises(ViewError, match="preview scale"):
        worker.update_settings(preview_scale=5.0)
    assert worker.settings.output == "rgb" and worker.settings.preview_scale == 0.25
