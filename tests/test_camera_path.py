"""Camera paths: orbit, spiral, spline through key cameras, JSON files (round trip, keyframes,
errors). Pure functions over camera rigs of scenes built here; no training."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest
import torch

from ngpkit.cameras import Cameras, Normalization, look_at
from ngpkit.cameras.path_file import load_camera_path, save_camera_path
from ngpkit.cameras.paths import catmull_rom, interp_path, make_path, orbit_path, output_size, path_bounds, spiral_path
from ngpkit.data import load_scene
from ngpkit.data.normalize import apply_normalization, unit_cube_normalization
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError


@pytest.fixture(scope="module")
def object_scene(tmp_path_factory):
    """The synthetic Blender scene moved into instant-ngp's unit cube (centre 0.5, scale 1/3)."""
    scene = load_scene(generate(tmp_path_factory.mktemp("cp") / "scene", res=16, views=12))
    return apply_normalization(scene, unit_cube_normalization(scene))


@pytest.fixture(scope="module")
def rig(object_scene):
    return object_scene.rig()


def rotated_norm() -> Normalization:
    """A similarity with a non-trivial rotation, scale and offset."""
    c, s = math.cos(0.7), math.sin(0.7)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    return Normalization(scale=0.37, offset=(0.2, -0.5, 1.1), rotation=tuple(map(tuple, rot.tolist())))


def axis_distance(c2w: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Distance of `point` from each camera's optical axis; negative projections are reported as inf."""
    origin, forward = c2w[:, :3, 3], -c2w[:, :3, 2]
    v = point - origin
    along = np.einsum("ij,ij->i", v, forward)
    perp = np.linalg.norm(v - along[:, None] * forward, axis=1)
    return np.where(along > 0, perp, np.inf)


def cams_np(cams: Cameras) -> np.ndarray:
    return cams.c2w.double().numpy()


def test_orbit_counts_looks_at_centre_keeps_radius_and_elevation(object_scene, rig):
    cams = orbit_path(rig, 17, 40, 30)
    c2w = cams_np(cams)
    center, up = rig.center, rig.up()
    assert len(cams) == 17 and int(cams.width[0]) == 40 and int(cams.height[0]) == 30
    np.testing.assert_allclose(center, [0.5, 0.5, 0.5], atol=1e-6)  # the AABB centre after x / 3 + 0.5
    assert axis_distance(c2w, center).max() < 1e-5
    offsets = c2w[:, :3, 3] - center
    dist = np.linalg.norm(offsets, axis=1)
    train = rig.c2w()[:, :3, 3] - center
    np.testing.assert_allclose(dist, np.linalg.norm(train, axis=1).mean(), rtol=1e-5)
    elev = np.arcsin(offsets @ up / dist)
    want = np.clip(np.arcsin(train @ up / np.linalg.norm(train, axis=1)).mean(), -1.4, 1.4)
    np.testing.assert_allclose(elev, want, atol=1e-5)
    # equal azimuth steps: a full turn in 17 equal chords
    chords = np.linalg.norm(np.diff(np.concatenate([offsets, offsets[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(chords, chords.mean(), rtol=1e-4)
    # the camera's up axis leans towards the world up (no rolled frames)
    assert (c2w[:, :3, 1] @ up).min() > 0.5
    # horizontal field of view kept from training at the new width
    ref = int(object_scene.splits["train"][0])
    fov_train = 2 * math.atan(0.5 * float(object_scene.cameras.width[ref]) / float(object_scene.cameras.fx[ref]))
    assert 2 * math.atan(0.5 * 40 / float(cams.fx[0])) == pytest.approx(fov_train, rel=1e-5)


def test_scene_centre_is_least_squares_point_of_optical_axes(object_scene):
    target = np.array([0.3, -0.2, 0.45])
    rng = np.random.default_rng(0)
    poses = [look_at(target + 3 * v / np.linalg.norm(v), target, [0, 0, 1]) for v in rng.normal(size=(9, 3))]
    cams = Cameras.create(np.stack(poses), 20.0, 20.0, 8.0, 8.0, 16, 16)
    scene = dataclasses.replace(object_scene, cameras=cams, kind="unbounded", background="none",
                                splits={"train": np.arange(9)}, near=np.full(9, 1.0), far=np.full(9, 5.0),
                                names=[f"v{i}" for i in range(9)], images=[np.zeros((16, 16, 3), np.uint8)] * 9)
    np.testing.assert_allclose(scene.center(), target, atol=1e-5)
    assert axis_distance(cams_np(orbit_path(scene.rig(), 5, 16, 16)), target).max() < 1e-4


def forward_scene(object_scene, n: int = 15):
    """A forward-facing capture: cameras on a small jittered grid all looking along -z."""
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = rng.uniform([-0.4, -0.2, -0.05], [0.4, 0.2, 0.05], size=(n, 3))
    cams = Cameras.create(poses, 30.0, 30.0, 12.0, 8.0, 24, 16)
    return dataclasses.replace(object_scene, cameras=cams, kind="forward-facing", background="none",
                               splits={"train": np.arange(n)}, near=np.full(n, 1.5), far=np.full(n, 8.0),
                               names=[f"v{i}" for i in range(n)], images=[np.zeros((16, 24, 3), np.uint8)] * n)


def test_spiral_looks_at_focus_and_spans_percentile_radii(object_scene):
    scene = forward_scene(object_scene)
    cams = spiral_path(scene.rig(), 40, 24, 16)
    c2w = cams_np(cams)
    assert len(cams) == 40
    close, inf = 1.5 * 0.9, 8.0 * 5.0
    focus = 1.0 / (0.25 / close + 0.75 / inf)
    pos = scene.rig().c2w()[:, :3, 3]
    target = pos.mean(0) + np.array([0.0, 0.0, -focus])  # the average pose is the identity rotation here
    assert axis_distance(c2w, target).max() < 1e-5
    rads = np.percentile(np.abs(pos - pos.mean(0)), 90, axis=0)
    local = c2w[:, :3, 3] - pos.mean(0)
    assert np.all(np.abs(local) <= rads + 1e-6)  # float32 poses
    np.testing.assert_allclose(np.abs(local[:, :2]).max(0), rads[:2], rtol=0.02)  # theta sweeps two full turns
    np.testing.assert_allclose(local[0], [rads[0], 0.0, 0.0], atol=1e-6)  # theta = 0 starts on the x radius


def test_spiral_refuses_cameras_looking_all_around(rig):
    with pytest.raises(NgpError, match="forward-facing"):
        spiral_path(rig, 10, 16, 16)


def test_catmull_rom_passes_keys_and_reproduces_linear_motion():
    t = np.array([0.0, 0.5, 1.7, 2.0, 3.5])
    linear = 0.3 + np.outer(t, [1.0, -2.0, 0.5])
    q = np.linspace(0, 3.5, 50)
    np.testing.assert_allclose(catmull_rom(t, linear, q), 0.3 + np.outer(q, [1.0, -2.0, 0.5]), atol=1e-12)
    values = np.random.default_rng(2).normal(size=(5, 3))
    np.testing.assert_allclose(catmull_rom(t, values, t), values, atol=1e-12)


def test_interp_passes_through_key_cameras_and_is_smooth(rig):
    views = [0, 3, 5, 7]
    m = 6
    cams = interp_path(rig, (len(views) - 1) * m + 1, 20, 20, views)
    c2w = cams_np(cams)
    keys = rig.c2w()[views]
    np.testing.assert_allclose(c2w[::m], keys, atol=1e-6)
    rot = c2w[:, :3, :3]
    np.testing.assert_allclose(rot.transpose(0, 2, 1) @ rot, np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
    steps = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.5 * np.linalg.norm(np.diff(keys[:, :3, 3], axis=0), axis=1).max()  # no jumps
    assert not np.allclose(c2w[1], keys[0]) and not np.allclose(c2w[1], keys[1])


def test_interp_rejects_bad_views(rig):
    with pytest.raises(NgpError, match="out of range"):
        interp_path(rig, 5, 16, 16, [0, 99])
    with pytest.raises(NgpError, match="at least two"):
        interp_path(rig, 5, 16, 16, [2])


def test_file_round_trip_through_a_rotated_normalization(object_scene, tmp_path):
    scene = apply_normalization(object_scene, rotated_norm())
    cams = orbit_path(scene.rig(), 9, 30, 20)
    path = tmp_path / "orbit.json"
    save_camera_path(path, cams, scene.rig(), fps=12.0)
    back, fps = load_camera_path(path, scene.rig())
    assert fps == 12.0 and len(back) == 9
    np.testing.assert_allclose(cams_np(back), cams_np(cams), atol=2e-5)
    for name in ("fy", "cx", "cy", "width", "height"):
        np.testing.assert_allclose(getattr(back, name).numpy(), getattr(cams, name).numpy(), rtol=1e-5)
    # the file holds the dataset's own coordinates: undo the scene's normalization by hand
    world = np.array(json.loads(path.read_text())["frames"][0]["c2w"])
    m = scene.normalization.matrix().numpy()
    np.testing.assert_allclose(m[:3, :3] @ world[:3, 3] + m[:3, 3], cams_np(cams)[0, :3, 3], atol=1e-6)


def test_file_keyframes_interpolate_by_time_in_world_frame(object_scene, tmp_path):
    scene = apply_normalization(object_scene, rotated_norm())
    path = tmp_path / "keys.json"
    path.write_text(json.dumps({
        "fps": 10, "width": 32, "height": 24, "up": [0, 0, 1],
        "frames": [{"position": [4, 0, 1], "look_at": [0, 0, 0], "fov_deg": 30, "time": 0.0},
                   {"position": [0, 4, 1], "look_at": [0, 0, 0], "fov_deg": 50, "time": 1.0}]}))
    cams, fps = load_camera_path(path, scene.rig())
    assert fps == 10 and len(cams) == 11 and int(cams.width[0]) == 32 and int(cams.height[0]) == 24
    m = scene.normalization.matrix().numpy()
    world_mid = np.array([2.0, 2.0, 1.0])  # two keys: the Catmull-Rom segment is the straight line
    np.testing.assert_allclose(cams_np(cams)[5, :3, 3], m[:3, :3] @ world_mid + m[:3, 3], atol=1e-5)
    c2w = cams_np(cams)
    assert axis_distance(c2w[[0, 10]], m[:3, 3]).max() < 1e-5  # the keys look at the world origin
    # key 1 is key 0 turned 90 degrees about world z, so the middle frame is key 0 turned by 45
    rn = np.asarray(scene.normalization.rotation)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rz45 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(c2w[5, :3, :3], rn @ rz45 @ rn.T @ c2w[0, :3, :3], atol=1e-5)
    fov = 2 * np.degrees(np.arctan(0.5 * 24 / cams.fy.double().numpy()))
    np.testing.assert_allclose(fov[[0, 5, 10]], [30.0, 40.0, 50.0], atol=1e-4)  # vertical FOV, linear here
    resampled, _ = load_camera_path(path, scene.rig(), frames=4)
    assert len(resampled) == 4
    np.testing.assert_allclose(cams_np(resampled)[-1], cams_np(cams)[-1], atol=1e-6)


def test_file_without_times_renders_frames_as_listed(object_scene, tmp_path):
    path = tmp_path / "plain.json"
    eye = [[3, 1, 1], [1, 3, 1], [-2, 2, 2]]
    path.write_text(json.dumps({"frames": [{"position": e, "look_at": [0, 0, 0]} for e in eye]}))
    cams, fps = load_camera_path(path, object_scene.rig(), res=20)
    m = object_scene.normalization.matrix().numpy()
    np.testing.assert_allclose(cams_np(cams)[:, :3, 3], np.array(eye) @ m[:3, :3].T + m[:3, 3], atol=1e-5)
    assert fps == 30.0 and int(cams.width[0]) == 20


@pytest.mark.parametrize("content, message", [
    ("{not json", "malformed JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"frames": []}', "'frames' must be a non-empty list"),
    ('{"frames": [{"c2w": [[1, 0, 0, 0]]}]}', r"frames\[0\]\.c2w: expected a 4x4 or 3x4"),
    ('{"frames": [{"c2w": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}', r"frames\[0\]\.c2w: the rotation part"),
    ('{"frames": [{"position": [0, 0, 4], "look_at": [0, 0, 0]}, {"position": [1, 2, 3]}]}',
     r"frames\[1\]: give exactly one of"),
    ('{"frames": [{"look_at": [0, 0, 0]}]}', r"frames\[0\]: 'look_at' needs 'position'"),
    ('{"frames": [{"position": [0, 0, "x"], "look_at": [0, 0, 0]}]}', r"frames\[0\]\.position: expected a list of 3"),
    ('{"frames": [{"position": [1, 0, 4], "look_at": [1, 0, 4]}]}', r"frames\[0\]: position and look_at coincide"),
    ('{"frames": [{"position": [0, 0, 4], "look_at": [0, 0, 0], "fov": 40}]}', r"frames\[0\]: unknown key 'fov'"),
    ('{"frames": [{"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_deg": 0}]}', r"frames\[0\]\.fov_deg: must be pos"),
    ('{"frames": [{"position": [4, 0, 0], "look_at": [0, 0, 0], "time": 0},'
     ' {"position": [0, 4, 0], "look_at": [0, 0, 0]}]}', r"frames\[1\]: 'time' is given on some frames"),
    ('{"frames": [{"position": [4, 0, 0], "look_at": [0, 0, 0], "time": 1},'
     ' {"position": [0, 4, 0], "look_at": [0, 0, 0], "time": 1}]}', r"frames\[1\]\.time: times must increase"),
    ('{"fps": -1, "frames": [{"position": [4, 0, 0], "look_at": [0, 0, 0]}]}', "fps: must be positive"),
    ('{"width": 10.5, "frames": [{"position": [4, 0, 0], "look_at": [0, 0, 0]}]}', "width must be a positive integer"),
    ('{"speed": 2, "frames": [{"position": [4, 0, 0], "look_at": [0, 0, 0]}]}', "unknown key 'speed'"),
])
def test_malformed_camera_path_names_file_and_field(rig, tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(NgpError, match=message) as info:
        load_camera_path(path, rig)
    assert str(path) in str(info.value)


def test_unknown_kind_and_missing_file_are_clear_errors(rig, tmp_path):
    with pytest.raises(NgpError, match="unknown camera path 'circle'.*orbit, spiral, interp, file"):
        make_path("circle", rig)
    with pytest.raises(NgpError, match="--camera-path"):
        make_path("file", rig)
    with pytest.raises(NgpError, match="not found"):
        make_path("file", rig, camera_path=tmp_path / "missing.json")


def test_output_size_and_bounds(object_scene, rig):
    assert output_size(rig) == (16, 16)
    assert output_size(rig, res=41, even=True) == (42, 42)
    assert output_size(rig, width=21, height=15, even=True) == (22, 16)
    with pytest.raises(NgpError, match="both --width and --height"):
        output_size(rig, width=20)
    cams = orbit_path(rig, 3, 16, 16)
    near, far = path_bounds(rig, cams)
    idx = object_scene.splits["train"]
    np.testing.assert_allclose(near, object_scene.near[idx].mean(), rtol=1e-5)  # at the training distance
    np.testing.assert_allclose(far, object_scene.far[idx].mean(), rtol=1e-5)
    closer = dataclasses.replace(cams, c2w=cams.c2w.clone())
    center = torch.tensor(rig.center, dtype=torch.float32)
    closer.c2w[:, :3, 3] = center + 0.5 * (cams.c2w[:, :3, 3] - center)
    near2, far2 = path_bounds(rig, closer)
    shift = 0.5 * np.linalg.norm(cams_np(cams)[0, :3, 3] - rig.center)
    np.testing.assert_allclose(far - far2, shift, rtol=1e-4)


def nerfstudio_frames(c2w: np.ndarray, fov: float = 40.0) -> list[dict]:
    return [{"camera_to_world": m.reshape(-1).tolist(), "fov": fov, "aspect": 4 / 3} for m in c2w]


def test_a_nerfstudio_camera_path_renders_its_frames_in_the_dataset_frame(object_scene, tmp_path):
    """nerfstudio's camera_path.json: every listed frame, its size, fps and vertical fov; with its
    dataparser_transforms.json beside it, the poses are mapped from nerfstudio's scene frame back
    to the dataset's."""
    scene = apply_normalization(object_scene, rotated_norm())
    world = np.stack([look_at(e, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
                      for e in ([3.0, 1.0, 1.0], [1.0, 3.0, 1.0], [-2.0, 2.0, 2.0])])
    plain = {"camera_type": "perspective", "render_width": 40, "render_height": 30, "fps": 24, "seconds": 2,
             "keyframes": [], "smoothness_value": 0.5, "is_cycle": False, "crop": None,
             "camera_path": nerfstudio_frames(world)}
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "camera_path.json").write_text(json.dumps(plain))
    cams, fps = load_camera_path(tmp_path / "a" / "camera_path.json", scene.rig())
    assert fps == 24 and len(cams) == 3 and (int(cams.width[0]), int(cams.height[0])) == (40, 30)
    expected = scene.normalization.apply_to_c2w(torch.as_tensor(world)).numpy()
    np.testing.assert_allclose(cams_np(cams), expected, atol=1e-5)
    np.testing.assert_allclose(2 * np.degrees(np.arctan(15 / cams.fy.double().numpy())), 40.0, atol=1e-4)
    # the same path in nerfstudio's scene frame (its data parser rotated, shifted and scaled the poses)
    c, s = math.cos(0.7), math.sin(0.7)
    transform = np.array([[c, -s, 0.0, 0.2], [s, c, 0.0, -0.1], [0.0, 0.0, 1.0, 0.3]])
    moved = np.einsum("ij,njk->nik", np.vstack([transform, [0, 0, 0, 1]]), world)
    moved[:, :3, 3] *= 0.25
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "camera_path.json").write_text(json.dumps({**plain, "camera_path": nerfstudio_frames(moved)}))
    (tmp_path / "b" / "dataparser_transforms.json").write_text(json.dumps({"transform": transform.tolist(),
                                                                           "scale": 0.25}))
    back, _ = load_camera_path(tmp_path / "b" / "camera_path.json", scene.rig())
    np.testing.assert_allclose(cams_np(back), cams_np(cams), atol=1e-5)


@pytest.mark.parametrize("change, message", [
    ({"camera_type": "fisheye"}, "camera_type 'fisheye': only perspective nerfstudio paths are rendered"),
    ({"camera_path": []}, "'camera_path' must be a non-empty list"),
    ({"camera_path": [{"fov": 40}]}, "camera_path[0]: missing 'camera_to_world'"),
    ({"camera_path": [{"camera_to_world": [1, 2, 3]}]}, "camera_path[0].camera_to_world: expected 16 numbers"),
    ({"look": 1}, "unknown key 'look' for a nerfstudio camera path"),
])
def test_a_malformed_nerfstudio_path_names_the_field(rig, tmp_path, change, message):
    path = tmp_path / "camera_path.json"
    path.write_text(json.dumps({"camera_path": nerfstudio_frames(np.eye(4)[None]), **change}))
    with pytest.raises(NgpError, match=re.escape(message)):
        load_camera_path(path, rig)
