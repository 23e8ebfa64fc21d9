"""Data that is wrong in ways the readers used to miss: a NaN vertex (trimesh's processing dropped
it with its faces), a non-orthonormal or mirrored camera rotation, a COLMAP model missing
cameras.bin, a poses_bounds.npy that is not a NumPy array."""

from __future__ import annotations

import json
import pickle
import warnings

import numpy as np
import pytest
import trimesh
from data_helpers import make_blender, make_llff, opengl_c2w_to_colmap, orbit_poses, write_colmap, write_png

from ngpkit.data import load_scene
from ngpkit.errors import DatasetError
from ngpkit.meshes.sdf import load_mesh

TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


def test_an_obj_with_a_nan_vertex_is_an_error_not_fewer_faces(tmp_path):
    bad = tmp_path / "nan.obj"
    bad.write_text(TETRA.replace("v 0 0 1", "v nan 0 1"))
    assert len(trimesh.load(str(bad), force="mesh", process=True).faces) == 1  # what processing hid: 3 faces lost
    with pytest.raises(DatasetError, match=r"nan.obj: 1 of 4 vertices have non-finite coordinates .*\[nan, 0.0, 1.0\]"):
        load_mesh(bad)
    inf = tmp_path / "inf.obj"
    inf.write_text(TETRA.replace("v 1 0 0", "v inf 0 0"))
    with pytest.raises(DatasetError, match="inf.obj: 1 of 4 vertices have non-finite"):
        load_mesh(inf)
    good = tmp_path / "good.obj"
    good.write_text(TETRA + "v 0 0 0\n")  # a duplicate, unreferenced vertex: merged and dropped as before
    mesh = load_mesh(good)
    assert len(mesh.faces) == 4 and len(mesh.vertices) == 4


def _blender_with_pose(root, frame: int, transform) -> None:
    make_blender(root, {"train": 4, "test": 2})
    path = root / "transforms_train.json"
    data = json.loads(path.read_text())
    data["frames"][frame]["transform_matrix"] = transform
    path.write_text(json.dumps(data))


def test_a_non_orthonormal_rotation_is_reorthonormalised_with_a_warning_naming_the_frame(tmp_path):
    pose = orbit_poses(4, seed=len("train"))[2]
    skewed = pose.copy()
    skewed[:3, :3] = skewed[:3, :3] @ np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 1.0]])
    _blender_with_pose(tmp_path, 2, skewed.tolist())
    with pytest.warns(UserWarning, match=r"transforms_train.json: 1 of 6 camera rotations are not orthonormal "
                                         r"\(largest \|R\^T R - I\| = .*, frame 2\); replaced by the nearest rotation"):
        scene = load_scene(tmp_path)
    index = scene.names.index("train/r_2")
    rot = scene.cameras.c2w[index, :3, :3].double().numpy()
    assert np.abs(rot.T @ rot - np.eye(3)).max() < 1e-5 and np.linalg.det(rot) > 0
    u, _, vt = np.linalg.svd(skewed[:3, :3])
    assert np.allclose(rot, u @ vt, atol=1e-5)  # the nearest rotation
    assert np.allclose(scene.cameras.c2w[index, :3, 3].double().numpy(), skewed[:3, 3], atol=1e-5)


def test_an_orthonormal_dataset_loads_without_a_warning(tmp_path):
    make_blender(tmp_path, {"train": 4, "test": 2})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scene(tmp_path)


def test_a_mirrored_rotation_is_an_error(tmp_path):
    pose = orbit_poses(4, seed=len("train"))[1]
    pose[:3, 0] *= -1
    _blender_with_pose(tmp_path, 1, pose.tolist())
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 1: 'transform_matrix' is a reflection"):
        load_scene(tmp_path)


def _colmap(root, binary: bool = True) -> None:
    poses = orbit_poses(3)
    images = []
    for i, c2w in enumerate(poses):
        q, t = opengl_c2w_to_colmap(c2w)
        images.append((i + 1, q, t, 1, f"img{i}.png", []))
        write_png(root / "images" / f"img{i}.png", np.full((6, 8, 3), 100, np.uint8))
    write_colmap(root / "sparse" / "0", [(1, "PINHOLE", 8, 6, [10.0, 10.0, 4.0, 3.0])], images,
                 [(1, np.zeros(3), [(1, 0)])], binary)


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_without_cameras_names_the_missing_file(tmp_path, binary):
    _colmap(tmp_path, binary)
    suffix = ".bin" if binary else ".txt"
    (tmp_path / "sparse" / "0" / f"cameras{suffix}").unlink()
    with pytest.raises(DatasetError, match=r"sparse/0: COLMAP model without cameras.bin \(or cameras.txt\); the "
                                           rf"folder has images{suffix}, points3D{suffix}"):
        load_scene(tmp_path)
    (tmp_path / "sparse" / "0" / f"images{suffix}").unlink()  # only points3D left: still a COLMAP model, broken
    with pytest.raises(DatasetError, match=r"without cameras.bin \(or cameras.txt\) and images.bin"):
        load_scene(tmp_path)


def test_colmap_complete_model_still_loads(tmp_path):
    _colmap(tmp_path)
    assert load_scene(tmp_path).format == "colmap"


def _llff(root):
    poses = np.stack([np.concatenate([np.eye(3)[:, [1, 0, 2]] * [1, -1, 1], [[i * 0.1], [0.0], [0.0]]], axis=1)
                      for i in range(3)])
    make_llff(root, poses, np.tile([1.0, 10.0], (3, 1)), (6.0, 8.0, 10.0), {"images": (8, 6)})


@pytest.mark.parametrize("content, message", [
    (pickle.dumps([[0.0] * 17]), "not a NumPy .npy file"),
    (b"just some text\n", "not a NumPy .npy file"),
])
def test_poses_bounds_that_is_not_numpy_says_so(tmp_path, content, message):
    _llff(tmp_path)
    (tmp_path / "poses_bounds.npy").write_bytes(content)
    with pytest.raises(DatasetError, match=f"poses_bounds.npy: {message}") as err:
        load_scene(tmp_path)
    assert "pickle" not in str(err.value)


def test_poses_bounds_of_objects_or_strings_says_so(tmp_path):
    _llff(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.array([{"a": 1}] * 17, dtype=object).reshape(1, 17), allow_pickle=True)
    with pytest.raises(DatasetError, match="poses_bounds.npy: cannot read the array: it holds Python objects"):
        load_scene(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.full((3, 17), "x"))
    with pytest.raises(DatasetError, match="poses_bounds.npy: expected an N x 17 float array, got <U1"):
        load_scene(tmp_path)
