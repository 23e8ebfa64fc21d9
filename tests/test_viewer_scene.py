"""What the viewer's 3D view shows besides the render: training frustums with thumbnails (from the
scene's images, or read back from the dataset for a run opened without them), the scene box, and the
sparse points `ngp process` names in transforms.json, mapped into the method's frame; a damaged point
cloud is one log line, not a crash."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
import trimesh
from tiny_run import make_tiny_run
from viewer_support import StandInScene, StandInTask, ViserClient, make_rig

from ngpkit.cameras import Normalization
from ngpkit.viewer.app import Viewer
from ngpkit.viewer.camera import viser_pose
from ngpkit.viewer.scene_objects import MAX_POINTS, THUMBNAIL_SIDE, read_points, sparse_points_file, thumbnail


def write_points(root, xyz, rgb, name="points.ply"):
    root.mkdir(parents=True, exist_ok=True)
    trimesh.PointCloud(xyz, colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)).export(root / name)
    (root / "transforms.json").write_text(json.dumps({"ply_file_path": name, "frames": []}))


def test_sparse_points_are_read_into_the_method_frame(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    xyz, rgb = rng.normal(size=(50, 3)), rng.integers(0, 256, (50, 3), dtype=np.uint8)
    write_points(tmp_path / "scene", xyz, rgb)
    path = sparse_points_file(tmp_path / "scene")
    assert path == tmp_path / "scene" / "points.ply"
    norm = Normalization(scale=0.5, offset=(1.0, -2.0, 0.25))
    got, colors = read_points(path, norm)
    np.testing.assert_allclose(got, xyz * 0.5 + np.array([1.0, -2.0, 0.25]), atol=1e-5)
    np.testing.assert_array_equal(colors, rgb)
    monkeypatch.setattr("ngpkit.viewer.scene_objects.MAX_POINTS", 10)
    assert len(read_points(path, norm)[0]) == 10 < MAX_POINTS  # large clouds are subsampled


def test_scenes_without_points(tmp_path):
    assert sparse_points_file(None) is None and sparse_points_file(tmp_path) is None
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": []}))
    assert sparse_points_file(tmp_path) is None
    (tmp_path / "transforms.json").write_text(json.dumps({"ply_file_path": "gone.ply"}))
    assert sparse_points_file(tmp_path) is None
    (tmp_path / "transforms.json").write_text("{ not json")
    assert sparse_points_file(tmp_path) is None


def test_thumbnails_composite_alpha_and_stay_small():
    rgba = np.zeros((300, 200, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[:150, :, 3] = 255  # top half opaque red, bottom half transparent
    thumb = thumbnail(rgba, "white")
    assert thumb.shape == (THUMBNAIL_SIDE, 64, 3)
    np.testing.assert_array_equal(thumb[5, 5], [255, 0, 0])
    np.testing.assert_array_equal(thumb[-5, 5], [255, 255, 255])


def test_viewer_shows_cameras_box_and_points(tmp_path, caplog):
    rig = make_rig()
    rng = np.random.default_rng(1)
    write_points(tmp_path / "scene", rng.normal(size=(30, 3)), rng.integers(0, 256, (30, 3), dtype=np.uint8))
    images = [np.full((32, 48, 3), 40 * k, np.uint8) for k in range(len(rig))]
    scene = StandInScene(rig, root=tmp_path / "scene", images=images)
    viewer = Viewer(StandInTask(), scene, tmp_path / "run", "127.0.0.1", 0).start()
    try:
        assert [k for k, _ in viewer.frustums] == list(range(6))
        assert all(h.image is not None and h.image.shape == (64, THUMBNAIL_SIDE, 3) for _, h in viewer.frustums)
        assert viewer.box is not None and tuple(viewer.box.dimensions) == (2.0, 2.0, 2.0)
        assert viewer.points is not None and viewer.points.points.shape == (30, 3)
        client = ViserClient(viewer.url)
        wxyz, position = viser_pose(rig.c2w()[0])
        client.send_camera(wxyz, position, math.radians(50.0), 64, 48)
        client.wait_frames(1)
        kinds = [m["type"] for m in client.messages]
        assert kinds.count("CameraFrustumMessage") == 6 and "BoxMessage" in kinds and "PointCloudMessage" in kinds
        client.close()
    finally:
        viewer.stop()
    (tmp_path / "scene" / "points.ply").write_bytes(b"ply\nformat nonsense\n")  # a damaged cloud: one line
    caplog.set_level(logging.WARNING, logger="ngpkit.viewer")
    viewer = Viewer(StandInTask(), scene, tmp_path / "run", "127.0.0.1", 0).start()
    try:
        assert viewer.points is None
        assert sum("sparse points" in r.getMessage() and "not shown" in r.getMessage() for r in caplog.records) == 1
    finally:
        viewer.stop()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("viewer-scene"))


def test_thumbnails_are_read_back_for_a_run_opened_without_images(run_dir, tmp_path):
    from ngpkit.commands.common import open_radiance_run
    from ngpkit.viewer.thumbnails import dataset_train_images

    task, scene = open_radiance_run(run_dir, None, "cpu", "view")
    assert len(scene.images) == 0  # reopened from RUN/scene.json
    images = dataset_train_images(run_dir, None, scene)
    assert images is not None and len(images) == len(scene.train_indices())
    viewer = Viewer(task, scene, run_dir, "127.0.0.1", 0, thumbnails=lambda: dataset_train_images(run_dir, None, scene))
    viewer.start()
    try:
        assert viewer.thumbnails_done.wait(120)
        assert all(h.image is not None for _, h in viewer.frustums)
    finally:
        viewer.stop()
    assert dataset_train_images(run_dir, tmp_path / "moved-away", scene) is None  # gone: no thumbnails, no error
