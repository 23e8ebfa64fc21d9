"""nerfstudio's transforms.json read as nerfstudio means it: camera models, global and per-frame
intrinsics, applied_transform (poses left as they are), masks, depth maps (warned, not read),
ply_file_path (noted), split lists, and one-line errors naming the file and field."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from data_helpers import orbit_poses, pattern, write_png

from ngpkit.cameras import OPENCV, OPENCV_FISHEYE, PINHOLE
from ngpkit.cli import main
from ngpkit.data import detect_format, load_scene
from ngpkit.errors import DatasetError

W, H = 10, 8
# ns-process-data's applied_transform for COLMAP: world y and z swapped, z negated
COLMAP_APPLIED = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0]]


def write_ns(root, count=4, frame_keys=None, channels=3, **globals_):
    """nerfstudio's layout: images/frame_0000N.png and transforms.json (the global keys given, each
    frame's own keys from frame_keys[i])."""
    poses = orbit_poses(count, seed=3)
    frames = []
    for i in range(count):
        rel = f"images/frame_{i + 1:05d}.png"
        write_png(root / rel, pattern(H, W, channels, i))
        frames.append({"file_path": rel, "transform_matrix": poses[i].tolist(), "colmap_im_id": i + 1,
                       **((frame_keys or {}).get(i, {}))})
    data = {"w": W, "h": H, "fl_x": 12.0, "fl_y": 13.0, "cx": 4.5, "cy": 3.75, **globals_, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(data))
    return np.stack(poses), data


def dataset_poses(scene) -> np.ndarray:
    return scene.normalization.c2w_to_world(scene.cameras.c2w.double().numpy())


def test_opencv_global_intrinsics_poses_as_given_and_applied_transform_kept(tmp_path):
    poses, _ = write_ns(tmp_path, camera_model="OPENCV", k1=-0.1, k2=0.02, p1=1e-3, p2=-2e-3,
                        applied_transform=COLMAP_APPLIED, ply_file_path="sparse_pc.ply")
    assert detect_format(tmp_path) == "nerfstudio" and detect_format(tmp_path / "transforms.json") == "nerfstudio"
    scene = load_scene(tmp_path)
    assert scene.format == "nerfstudio" and len(scene) == 4
    c = scene.cameras
    assert c.model.tolist() == [OPENCV] * 4
    assert c.fx.tolist() == [12.0] * 4 and c.fy.tolist() == [13.0] * 4 and c.cy.tolist() == [3.75] * 4
    np.testing.assert_allclose(c.dist[0].numpy(), [-0.1, 0.02, 1e-3, -2e-3, 0.0, 0.0], atol=1e-7)
    # transform_matrix is already in the saved (dataset) frame: not mapped back by applied_transform
    np.testing.assert_allclose(dataset_poses(scene), poses, atol=1e-5)
    assert scene.meta["applied_transform"] == COLMAP_APPLIED
    assert "not read" in scene.meta["ply_file_path"]
    # nerfstudio's scene frame: centred on the cameras, the farthest camera coordinate at 1
    centres = c.c2w[:, :3, 3].double().numpy()
    assert np.abs(centres.mean(0)).max() < 1e-5 and np.abs(centres).max() == pytest.approx(1.0, abs=1e-6)
    assert scene.kind == "unbounded" and scene.extent_scale is None
    np.testing.assert_array_equal(scene.images[2], pattern(H, W, 3, 2))


def test_per_frame_intrinsics_and_models(tmp_path):
    keys = {1: {"fl_x": 20.0, "fl_y": 21.0, "cx": 5.0, "cy": 4.0, "k1": 0.05, "p2": 0.001},
            2: {"w": W, "h": H, "k1": 0.0, "k2": 0.0}}
    write_ns(tmp_path, frame_keys=keys, camera_model="PINHOLE")
    c = load_scene(tmp_path).cameras
    assert c.fx.tolist() == [12.0, 20.0, 12.0, 12.0] and c.cx.tolist() == [4.5, 5.0, 4.5, 4.5]
    # nerfstudio reads the distortion keys whatever the perspective model: a frame with k1 is OPENCV
    assert c.model.tolist() == [PINHOLE, OPENCV, PINHOLE, PINHOLE]
    np.testing.assert_allclose(c.dist[1].numpy(), [0.05, 0.0, 0.0, 0.001, 0.0, 0.0], atol=1e-7)


def test_opencv_fisheye_k1_to_k4(tmp_path):
    write_ns(tmp_path, camera_model="OPENCV_FISHEYE", k1=0.1, k2=-0.02, k3=0.003, k4=-0.0004)
    c = load_scene(tmp_path).cameras
    assert c.model.tolist() == [OPENCV_FISHEYE] * 4
    np.testing.assert_allclose(c.dist[0].numpy(), [0.1, -0.02, 0.0, 0.0, 0.003, -0.0004], atol=1e-7)


def test_masks_split_lists_and_depth_maps(tmp_path):
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :3] = 0
    write_png(tmp_path / "masks" / "frame_00002.png", mask)
    (tmp_path / "depth").mkdir()
    keys = {1: {"mask_path": "masks/frame_00002.png", "depth_file_path": "depth/frame_00002.png"}}
    write_ns(tmp_path, count=5, frame_keys=keys, camera_model="OPENCV",
             train_filenames=["images/frame_00001.png", "./images/frame_00003.png", "images/frame_00005.png"],
             val_filenames=["images/frame_00002.png"], test_filenames=["images/frame_00004.png"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = load_scene(tmp_path)
    messages = [str(w.message) for w in caught]
    assert any("depth_file_path" in m and "not read" in m for m in messages), messages
    assert scene.depths is None and "not read" in scene.meta["depth_file_path"]
    assert {k: v.tolist() for k, v in scene.splits.items()} == {"train": [0, 2, 4], "val": [1], "test": [3]}
    assert scene.mask(0) is None
    assert scene.mask(1)[:, :3].sum() == 0 and scene.mask(1)[:, 3:].all()


def test_an_rgba_capture_is_an_object_in_the_scene_box(tmp_path):
    write_ns(tmp_path, channels=4, camera_model="OPENCV")
    scene = load_scene(tmp_path)
    assert scene.kind == "object" and scene.extent_scale == 1.0
    assert scene.aabb.tolist() == [[-1.0] * 3, [1.0] * 3]


def test_instant_ngp_files_stay_instant_ngp(tmp_path):
    write_ns(tmp_path, camera_model="OPENCV", aabb_scale=4)
    assert detect_format(tmp_path) == "instant-ngp"
    assert load_scene(tmp_path, format="ns").format == "nerfstudio"  # named, it is read as nerfstudio's


@pytest.mark.parametrize("change, message", [
    ({"camera_model": "EQUIRECTANGULAR"}, "camera_model 'EQUIRECTANGULAR' is not supported"),
    ({"camera_model": "OPENCV", "k4": 0.01}, "'k4' with camera_model OPENCV"),
    ({"camera_model": "OPENCV", "applied_transform": [[2.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]},
     "'applied_transform' is not a rotation and a translation"),
    ({"camera_model": "OPENCV", "applied_transform": [[1, 0, 0]]}, "'applied_transform' must be 3x4"),
    ({"camera_model": "OPENCV", "fl_x": "wide"}, "'fl_x' must be a number"),
    ({"camera_model": "OPENCV", "train_filenames": ["images/nope.png"]}, "'train_filenames' names 'images/nope.png'"),
])
def test_bad_fields_are_one_line_errors(tmp_path, capsys, change, message):
    write_ns(tmp_path, **change)
    with pytest.raises(DatasetError, match="transforms.json: .*" + message.replace("(", r"\(")):
        load_scene(tmp_path)
    assert main(["data", "info", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ngp: error: ") and "\n" not in err and message in err


def test_an_unknown_model_in_a_frame_names_the_frame(tmp_path):
    write_ns(tmp_path, frame_keys={2: {"camera_model": "FISHEYE624"}}, camera_model="OPENCV")
    with pytest.raises(DatasetError, match=r"transforms.json: frame 2: camera_model 'FISHEYE624' is not supported"):
        load_scene(tmp_path)


def test_a_mask_outside_the_folder_is_refused(tmp_path):
    root = tmp_path / "scene"
    write_png(tmp_path / "elsewhere.png", np.full((H, W), 255, np.uint8))
    write_ns(root, frame_keys={0: {"mask_path": "../elsewhere.png"}}, camera_model="OPENCV")
    with pytest.raises(DatasetError, match="outside the dataset folder"):
        load_scene(root)
    assert load_scene(root, allow_outside_paths=True).mask(0).all()
