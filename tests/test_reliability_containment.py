"""No reads outside the dataset: an image, mask or depth path that a dataset's files name must
resolve inside the dataset folder (`..` climbs, absolute paths and links out of it included),
else one error naming the frame and the path, unless the reader is told `allow_outside_paths`;
hostile image headers (a decompression bomb) are one line naming the file."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from data_helpers import make_blender, orbit_poses, pattern, write_png

from ngpkit.cli import main as ngp
from ngpkit.data import load_scene
from ngpkit.data.images import inside_dataset
from ngpkit.errors import DatasetError

OUTSIDE = "is outside the dataset folder"


@pytest.fixture
def blender(tmp_path: Path) -> Path:
    """A Blender scene in tmp/scene, and a readable image beside it in tmp/outside/secret.png."""
    make_blender(tmp_path / "scene", {"train": 3, "test": 1})
    write_png(tmp_path / "outside" / "secret.png", pattern(6, 8, 4, 99))
    return tmp_path / "scene"


def edit_frame(json_path: Path, index: int, **keys) -> None:
    data = json.loads(json_path.read_text())
    data["frames"][index].update(keys)
    json_path.write_text(json.dumps(data))


@pytest.mark.parametrize("rel", ["../outside/secret", "../outside/secret.png", "__ABSOLUTE__",
                                 "../../../../../../../../etc/passwd", "./train/../../outside/secret.png"])
def test_a_file_path_leaving_the_dataset_is_refused(blender: Path, rel: str) -> None:
    rel = str(blender.parent / "outside" / "secret.png") if rel == "__ABSOLUTE__" else rel
    if "passwd" in rel and not Path("/etc/passwd").is_file():
        pytest.skip("no /etc/passwd here")
    edit_frame(blender / "transforms_train.json", 1, file_path=rel)
    with pytest.raises(DatasetError, match=OUTSIDE) as err:
        load_scene(blender)
    message = str(err.value)
    assert message.startswith(f"{blender / 'transforms_train.json'}: frame 1: image {rel!r}: ")
    assert "--allow-outside-paths" in message and "\n" not in message


def test_the_explicit_option_reads_it(blender: Path) -> None:
    edit_frame(blender / "transforms_train.json", 1, file_path="../outside/secret")
    scene = load_scene(blender, allow_outside_paths=True)
    np.testing.assert_array_equal(scene.images[1], pattern(6, 8, 4, 99))


def test_masks_and_depth_maps_leaving_the_dataset_are_refused(blender: Path) -> None:
    edit_frame(blender / "transforms_train.json", 0, mask_path="../outside/secret.png")
    with pytest.raises(DatasetError, match=r"transforms_train\.json: frame 0: mask: .*secret\.png " + OUTSIDE):
        load_scene(blender)
    edit_frame(blender / "transforms_train.json", 0, mask_path=None)
    np.save(blender.parent / "outside" / "depth.npy", np.ones((6, 8), np.float32))
    edit_frame(blender / "transforms_train.json", 2, depth_path="../outside/depth.npy")
    with pytest.raises(DatasetError, match=r"frame 2: depth map: .*depth\.npy " + OUTSIDE):
        load_scene(blender)


def test_a_link_out_of_the_dataset_is_refused(blender: Path) -> None:
    image = blender / "train" / "r_2.png"
    image.unlink()
    image.symlink_to(blender.parent / "outside" / "secret.png")
    with pytest.raises(DatasetError, match=r"frame 2: image './train/r_2': .*outside/secret\.png " + OUTSIDE):
        load_scene(blender)
    inside = blender / "train" / "r_0.png"  # a link that stays inside the folder is fine
    image.unlink()
    image.symlink_to(inside)
    assert len(load_scene(blender)) == 4


def test_instant_ngp_frames_are_contained(tmp_path: Path) -> None:
    root = tmp_path / "capture"
    poses = orbit_poses(3)
    frames = []
    for i, pose in enumerate(poses):
        write_png(root / "images" / f"{i}.png", pattern(6, 8, 3, i))
        frames.append({"file_path": f"images/{i}.png", "transform_matrix": pose.tolist()})
    write_png(tmp_path / "elsewhere.png", pattern(6, 8, 3, 7))
    frames[2]["file_path"] = "../elsewhere.png"
    (root / "transforms.json").write_text(json.dumps({"fl_x": 8.0, "w": 8, "h": 6, "frames": frames}))
    with pytest.raises(DatasetError, match=r"transforms\.json: frame 2: image '\.\./elsewhere\.png': .*" + OUTSIDE):
        load_scene(root)
    assert len(load_scene(root, allow_outside_paths=True)) == 3


def test_the_cli_says_it_in_one_line(blender: Path, capsys) -> None:
    edit_frame(blender / "transforms_train.json", 1, file_path="../outside/secret")
    assert ngp(["data", "info", str(blender)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "frame 1: image '../outside/secret'" in err and OUTSIDE in err
    assert ngp(["data", "info", str(blender), "--allow-outside-paths", "--json"]) == 0  # the option reads it
    capsys.readouterr()


def test_training_takes_the_option_as_a_data_field(blender: Path) -> None:
    """`ngp train DATA --allow-outside-paths` (`data.allow_outside_paths`) reaches the reader."""
    from ngpkit.tasks import build_config, get_method

    edit_frame(blender / "transforms_train.json", 1, file_path="../outside/secret")
    method = get_method("ngp")
    with pytest.raises(DatasetError, match=OUTSIDE):
        method.load_data(build_config(method, overrides={"data.path": str(blender)}))
    config = build_config(method, overrides={"data.path": str(blender), "data.allow_outside_paths": True})
    np.testing.assert_array_equal(method.load_data(config).images[1], pattern(6, 8, 4, 99))


def test_inside_dataset_resolves_before_comparing(tmp_path: Path) -> None:
    (tmp_path / "ds" / "a").mkdir(parents=True)
    (tmp_path / "dsx").mkdir()
    assert inside_dataset(tmp_path / "ds" / "a" / ".." / "b.png", tmp_path / "ds", "f") is not None
    with pytest.raises(DatasetError, match=OUTSIDE):  # a sibling folder whose name starts the same
        inside_dataset(tmp_path / "dsx" / "b.png", tmp_path / "ds", "f")
    assert inside_dataset(None, tmp_path / "ds", "f") is None


# --- decompression bombs (item 9) --------------------------------------------------------------


def png_bomb(path: Path, side: int = 30000) -> None:
    """A PNG whose header promises side x side RGB pixels (900 million), with almost no data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) +
                     chunk(b"IEND", b""))


def test_a_png_bomb_in_ngp_process_images_is_one_line(tmp_path: Path, capsys) -> None:
    photos = tmp_path / "photos"
    for i in range(3):
        write_png(photos / f"p{i}.png", pattern(32, 32, 3, i))
    png_bomb(photos / "p3.png")
    assert ngp(["process", "images", str(photos), "--out", str(tmp_path / "scene")]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("ngp: error:")]
    assert len(lines) == 1 and "Traceback" not in err
    assert f"{photos / 'p3.png'}: refusing to decode" in lines[0] and "decompression bomb" in lines[0]
    assert not (tmp_path / "scene").exists()


def test_a_png_bomb_in_a_dataset_names_the_file(blender: Path) -> None:
    png_bomb(blender / "train" / "r_1.png")
    with pytest.raises(DatasetError, match=r"train/r_1\.png: cannot read image: .*decompression bomb"):
        load_scene(blender)
