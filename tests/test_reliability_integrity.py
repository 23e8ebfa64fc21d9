"""No silent corruption: a checkpoint or image cache whose bytes changed after it was written, and
every file a run reads back (config.json, frame.json, scene.json, the cache's index.json) with a
bad field, are one-line errors naming the file (and the field), never a wrong result or a
traceback; damaged files say what happened (empty, truncated, not a video)."""

from __future__ import annotations

import json
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_run import TINY_NERF, make_tiny_run

from ngpkit.cli import main as ngp
from ngpkit.data import load_scene
from ngpkit.data.image_store import INDEX, PIXELS, image_storage
from ngpkit.data.synthetic import generate
from ngpkit.errors import DatasetError, RunError
from ngpkit.imageio_utils import StoredImage
from ngpkit.runio import CHECKPOINT, load_checkpoint, save_checkpoint
from ngpkit.runs.scene_file import SCENE, check_scene_dict, read_scene
from ngpkit.tasks import build_config, get_method


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("integrity"), steps=4)


@pytest.fixture
def run(run_dir: Path, tmp_path: Path) -> Path:
    """A copy of the tiny run to damage."""
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    return copy


def one_line_error(argv: list[str], capsys) -> str:
    """The command's error: exit 2, one `ngp: error:` line on stderr, no traceback."""
    assert ngp(argv) == 2, argv
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("ngp: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def edit_json(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def record_offset(path: Path, name: str) -> int:
    """Where the data of zip record `name` begins in the file."""
    info = zipfile.ZipFile(path).getinfo(name)
    raw = path.read_bytes()
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    return info.header_offset + 30 + name_len + extra_len


# --- checkpoints (items 4 and 18) --------------------------------------------------------------


def test_flipped_bytes_inside_a_tensor_are_refused(run: Path, capsys) -> None:
    path = run / CHECKPOINT
    largest = max(zipfile.ZipFile(path).infolist(), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    at = record_offset(path, largest.filename) + largest.file_size // 2
    raw[at : at + 4] = bytes(b ^ 0xFF for b in raw[at : at + 4])
    path.write_bytes(bytes(raw))
    with pytest.raises(RunError, match=f"damaged checkpoint: record {largest.filename} fails its CRC32") as err:
        load_checkpoint(run)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    for argv in (["render", str(run), "--views", "0"], ["eval", str(run), "--no-lpips"]):
        assert "fails its CRC32" in one_line_error(argv, capsys)


def test_a_checkpoint_saved_without_ngpkit_loads(run: Path) -> None:
    """The CRCs are zip's own: any torch.save file (older runs included) carries them."""
    state = load_checkpoint(run)
    torch.save(state, run / CHECKPOINT)
    assert load_checkpoint(run)["step"] == state["step"]
    save_checkpoint(run / CHECKPOINT, state)
    assert load_checkpoint(run)["step"] == state["step"]


def test_empty_and_truncated_checkpoints_say_so(run: Path, capsys) -> None:
    path = run / CHECKPOINT
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(RunError, match=r"truncated checkpoint \([\d,]+ bytes, its end is missing"):
        load_checkpoint(run)
    assert "truncated checkpoint" in one_line_error(["render", str(run), "--views", "0"], capsys)
    path.write_bytes(b"")
    with pytest.raises(RunError, match=r"empty checkpoint \(0 bytes\)"):
        load_checkpoint(run)
    assert "empty checkpoint" in one_line_error(["eval", str(run), "--no-lpips"], capsys)


# --- another method's or size's checkpoint (item 10) -------------------------------------------


def test_a_checkpoint_of_another_size_or_method_is_one_line(run: Path, capsys) -> None:
    from ngpkit.tasks.image import ImageTask

    state = load_checkpoint(run)
    config = json.loads((run / "config.json").read_text())["config"]
    narrower = build_config(get_method("nerf"), overrides={**TINY_NERF, "model.width": 16, "data.path": config["data"]["path"]})
    method = get_method("nerf")
    scene = method.load_data(narrower)
    narrow = method.build(narrower, scene, method.data_record(narrower, scene), torch.device("cpu"))
    save_checkpoint(run / CHECKPOINT, {**state, "task": narrow.state_dict()})
    for argv in (["render", str(run), "--views", "0"], ["eval", str(run), "--no-lpips"]):
        line = one_line_error(argv, capsys)
        assert "does not match the nerf model its config.json describes" in line and "size mismatch" in line
    image = ImageTask(build_config(get_method("image"), overrides={"n_levels": 2, "log2_T": 8, "hidden": 16}),
                      StoredImage(np.zeros((8, 8, 3), np.uint8), None, linear=False))
    save_checkpoint(run / CHECKPOINT, {**state, "task": image.state_dict()})
    assert "does not match the nerf model" in one_line_error(["render", str(run), "--views", "0"], capsys)


# --- config.json and frame.json (item 13) ------------------------------------------------------


@pytest.mark.parametrize("key, value, expected", [
    ("config", [1, 2], "config.json: config: expected an object, got list"),
    ("method", [1, 2], "config.json: method: unknown method"),
    ("preset", [1], "config.json: preset: expected a name or null"),
    ("ablations", "x", "config.json: ablations: expected a list of names"),
])
def test_config_json_fields_are_checked(run: Path, capsys, key, value, expected) -> None:
    edit_json(run / "config.json", lambda d: d.__setitem__(key, value))
    assert expected in one_line_error(["render", str(run), "--views", "0"], capsys)


def test_saved_run_defaults_leave_a_malformed_config_to_the_check() -> None:
    import dataclasses

    method = dataclasses.replace(get_method("nerf"), saved_run_defaults={"sampler.n_fine": 8})
    assert method.upgrade_saved_config([1, 2]) == [1, 2]
    assert method.upgrade_saved_config({"sampler": 3}) == {"sampler": 3}


@pytest.mark.parametrize("frame, expected", [
    ([3], "frame.json: expected an object, got list"),
    ({}, "frame.json: missing field 'normalization'"),
    ({"normalization": {"scale": -1, "offset": [0, 0, 0]}}, "'scale' must be positive"),
    ({"normalization": {"scale": 1, "offset": [0, 0]}}, "3 'offset' values"),
    ({"normalization": {"scale": float("nan"), "offset": [0, 0, 0]}}, "must be finite"),
])
def test_frame_json_fields_are_checked(run: Path, capsys, frame, expected) -> None:
    (run / "frame.json").write_text(json.dumps(frame))
    line = one_line_error(["render", str(run), "--views", "0"], capsys)
    assert str(run / "frame.json") in line and expected in line


# --- scene.json (item 6) -----------------------------------------------------------------------


def _zero_pose(d: dict) -> None:
    d["cameras"]["c2w"][1] = [[0.0] * 4] * 4


def _scaled_pose(d: dict) -> None:
    d["cameras"]["c2w"][1] = [[2 * v for v in row[:3]] + [row[3]] for row in d["cameras"]["c2w"][1][:3]] + \
        [[0, 0, 0, 1]]


@pytest.mark.parametrize("change, expected", [
    (lambda d: d["cameras"]["fx"].__setitem__(0, float("nan")), r"cameras\.fx\[0\] \(view 'train/r_0'\) is not a finite"),
    (_zero_pose, r"cameras\.c2w\[1\] \(view 'train/r_1'\) is not a rigid camera-to-world matrix"),
    (_scaled_pose, r"cameras\.c2w\[1\] .* is not a rigid"),
    (lambda d: d["splits"]["test"].__setitem__(0, 999), r"splits\.test: view index 999 is out of range"),
    (lambda d: d["cameras"]["width"].__setitem__(0, -5), r"cameras\.width\[0\] .* is -5, not a whole number"),
    (lambda d: d["cameras"]["width"].__setitem__(0, 10**7), r"cameras\.width\[0\] .* is 1e\+07, not a whole"),
    (lambda d: d["near"].__setitem__(0, 9.0), r"far\[0\] .* not beyond its near 9"),
    (lambda d: d.__setitem__("kind", "blob"), r"kind: 'blob' is not one of"),
    (lambda d: d["cameras"].pop("fy"), r"missing field 'fy' \(in cameras\)"),
    (lambda d: d["cameras"].__setitem__("dist", [[0.0] * 5] * 8), r"cameras\.dist: expected Nx6 numbers"),
    (lambda d: d["normalization"].__setitem__("scale", 0), r"normalization: malformed"),
])
def test_scene_json_values_are_checked(run: Path, change, expected) -> None:
    edit_json(run / SCENE, change)
    with pytest.raises(RunError, match=expected) as err:
        read_scene(run)
    assert str(run / SCENE) in str(err.value) and "\n" not in str(err.value)


def test_scene_json_errors_are_one_line_in_the_commands(run: Path, capsys) -> None:
    edit_json(run / SCENE, lambda d: d["cameras"]["fx"].__setitem__(0, float("nan")))
    assert "scene.json: cameras.fx[0]" in one_line_error(["render", str(run), "--views", "0"], capsys)
    edit_json(run / SCENE, lambda d: d["cameras"]["fx"].__setitem__(0, 30.0) or d["splits"]["test"].append(999))
    assert "view index 999" in one_line_error(["export", "pointcloud", str(run), "--out", str(run / "p.ply")], capsys)


def test_scene_json_sizes_beyond_memory_are_refused_up_front(run: Path) -> None:
    data = json.loads((run / SCENE).read_text())
    data["cameras"]["width"][2] = data["cameras"]["height"][2] = 60000
    with pytest.raises(RunError, match=r"scene\.json: rendering its views needs at least 230\.4 GB .*\(60000x60000, "
                                       r"view 'train/r_2'\).*--data DATASET"):
        check_scene_dict(data, str(run / SCENE), available=10**9)
    check_scene_dict(data, str(run / SCENE), available=10**12)  # fits a larger machine


# --- the image cache (items 5 and 14) ----------------------------------------------------------


@pytest.fixture
def cache(tmp_path: Path) -> tuple[Path, Path]:
    """(a scene, the cache folder of its images)."""
    scene_dir = generate(tmp_path / "scene", res=16, views=6)
    with image_storage(cache_dir=tmp_path / "cache"):
        folder = load_scene(scene_dir).images.folder
    return scene_dir, folder


def load_cached(scene_dir: Path, folder: Path):
    with image_storage(cache_dir=folder.parent):
        return load_scene(scene_dir)


def test_damaged_cache_pixels_are_detected(cache) -> None:
    scene_dir, folder = cache
    pixels = np.fromfile(folder / PIXELS, np.uint8)
    nonzero = np.flatnonzero(pixels)
    pixels[nonzero[len(nonzero) // 2] :] = 0  # zeroed from the middle on, as a failed disk leaves it
    pixels.tofile(folder / PIXELS)
    with pytest.raises(DatasetError, match=r"pixels\.u8: image cache is damaged: image \d+ \(from .*\.png\) fails its "
                                           r"CRC32 check.*delete .* \(it is rebuilt") as err:
        load_cached(scene_dir, folder)
    assert "\n" not in str(err.value)
    shutil.rmtree(folder)
    assert len(load_cached(scene_dir, folder).images) == 6  # rebuilt


@pytest.mark.parametrize("change, expected", [
    (lambda d: d["offsets"].__setitem__(2, 10**30), r"'offsets'\[2\] is 1000000000000000000000000000000, not a whole"),
    (lambda d: d["offsets"].__setitem__(2, -1), r"'offsets'\[2\] is -1, not a whole number"),
    (lambda d: d["offsets"].__setitem__(2, "x"), r"'offsets'\[2\] is x, not a whole number"),
    (lambda d: d["offsets"].__setitem__(2, 17), r"'offsets'\[2\] is 17, but image 2 starts at byte \d+"),
    (lambda d: d["offsets"].pop(), r"'offsets' must be a list of 6 entries"),
    (lambda d: d["shapes"].__setitem__(0, [1, 2]), r"'shapes'\[0\] is \[1, 2\], not 3 whole numbers"),
    (lambda d: d["shapes"][0].__setitem__(2, 9), r"'shapes'\[0\] has 9 channels"),
    (lambda d: d.pop("crc32"), r"'crc32' must be a list"),
    (lambda d: d.__setitem__("version", 1), r"not an image-cache index of version 2"),
])
def test_bad_cache_index_fields_are_one_line(cache, change, expected) -> None:
    scene_dir, folder = cache
    edit_json(folder / INDEX, change)
    with pytest.raises(DatasetError, match=expected) as err:
        load_cached(scene_dir, folder)
    assert str(folder / INDEX) in str(err.value) and "\n" not in str(err.value) and "rebuilt" in str(err.value)


# --- videos (item 18) --------------------------------------------------------------------------


def test_a_text_file_named_mp4_is_not_a_video(tmp_path: Path, capsys) -> None:
    text, empty = tmp_path / "notes.mp4", tmp_path / "empty.mp4"
    text.write_text("shopping list: eggs, milk\n")
    empty.write_bytes(b"")
    assert one_line_error(["process", "video", str(text), "--out", str(tmp_path / "a")], capsys).endswith(
        f"{text}: a text file, not a video")
    assert one_line_error(["process", "video", str(empty), "--out", str(tmp_path / "b")], capsys).endswith(
        f"{empty}: an empty file (0 bytes), not a video")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
