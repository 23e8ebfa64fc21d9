"""Bad input to `ngp process`: each is one clear error (or warning) naming the file, exit status 2
from the CLI, and never a scene (or a temporary folder) left behind."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ngpkit.cli import main
from ngpkit.errors import DatasetError, NgpError
from ngpkit.process import pipeline
from ngpkit.process.images import camera_groups, prepare_images


def _noise_images(folder: Path, count: int, size=(96, 72), seed: int = 0, prefix: str = "img") -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for k in range(count):
        path = folder / f"{prefix}_{k:02d}.png"
        Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).save(path)
        paths.append(path)
    return paths


def _nothing_left(out: Path) -> None:
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*")), "a temporary folder was left beside --out"


def _cli_error(args: list[str], capsys) -> str:
    if args[1] != "colmap" and "--no-progress" not in args:
        args = args + ["--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ngp: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_fewer_than_three_images(tmp_path, capsys) -> None:
    _noise_images(tmp_path / "photos", 2)
    (tmp_path / "photos" / "notes.txt").write_text("not an image")
    err = _cli_error(["process", "images", str(tmp_path / "photos"), "--out", str(tmp_path / "scene")], capsys)
    assert str(tmp_path / "photos") in err and "found 2 image(s)" in err and "at least 3" in err
    _nothing_left(tmp_path / "scene")


def test_unreadable_image_is_named(tmp_path, capsys) -> None:
    _noise_images(tmp_path / "photos", 3)
    (tmp_path / "photos" / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    err = _cli_error(["process", "images", str(tmp_path / "photos"), "--out", str(tmp_path / "scene")], capsys)
    assert "broken.jpg: unreadable image" in err
    _nothing_left(tmp_path / "scene")


def test_undecodable_video_is_named(tmp_path, capsys) -> None:
    video = tmp_path / "clip.mp4"
    video.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    err = _cli_error(["process", "video", str(video), "--out", str(tmp_path / "scene")], capsys)
    assert f"{video}: cannot decode the video" in err
    _nothing_left(tmp_path / "scene")
    err = _cli_error(["process", "video", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "scene")], capsys)
    assert "missing.mp4: no such video file" in err


def test_unmatchable_images_say_what_to_try(tmp_path, capsys) -> None:
    """Unrelated noise images register nothing: the error names the folder and what to try."""
    _noise_images(tmp_path / "photos", 4, size=(64, 64))
    err = _cli_error(["process", "images", str(tmp_path / "photos"), "--out", str(tmp_path / "scene")], capsys)
    assert str(tmp_path / "photos") in err and "--matcher" in err and "--max-side" in err and "overlap" in err
    _nothing_left(tmp_path / "scene")


class _FakeModel:
    """The part of a pycolmap Reconstruction that the registration check reads."""

    def __init__(self, names: list[str]) -> None:
        self._names = names

    def reg_image_ids(self) -> list[int]:
        return list(range(len(self._names)))

    def image(self, i: int):
        return type("Image", (), {"name": self._names[i]})()


def test_too_few_registered_names_them_and_what_to_try(tmp_path) -> None:
    names = [f"f{k}.jpg" for k in range(10)]
    with pytest.raises(DatasetError) as info:
        pipeline.check_registered(tmp_path, names, _FakeModel(names[:4]), min_registered=0.5)
    text = str(info.value)
    assert "4 of 10 images registered" in text and "f4.jpg" in text and "f9.jpg" in text
    assert "sequential" in text and "overlap" in text and "--max-side" in text and "--min-registered" in text
    with pytest.warns(UserWarning, match="8 of 10 images registered; not registered: f8.jpg, f9.jpg"):
        pipeline.check_registered(tmp_path, names, _FakeModel(names[:8]), min_registered=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pipeline.check_registered(tmp_path, names, _FakeModel(names), min_registered=0.5)


def test_mixed_sizes_warn_or_fail_with_one_camera(tmp_path) -> None:
    paths = _noise_images(tmp_path / "photos", 3) + _noise_images(tmp_path / "photos2", 1, size=(80, 60), prefix="odd")
    with pytest.raises(DatasetError, match=r"mixed image sizes: most are 96x72 but .*odd_00.png \(80x60\).*--single-camera"):
        prepare_images(paths, tmp_path / "a", single_camera=True, progress=False)
    with pytest.warns(UserWarning, match=r"mixed image sizes.*80x60.*own camera"):
        images = prepare_images(paths, tmp_path / "b", single_camera=False, progress=False)
    assert [len(g) for g in camera_groups(images, single_camera=False)] == [3, 1]
    assert [len(g) for g in camera_groups(images, single_camera=True)] == [4]


def test_existing_out_is_refused_without_force(tmp_path, capsys) -> None:
    _noise_images(tmp_path / "photos", 3)
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    err = _cli_error(["process", "images", str(tmp_path / "photos"), "--out", str(out)], capsys)
    assert f"{out}: exists and is not empty; pass --force" in err
    assert (out / "keep.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    assert "is not a folder" in _cli_error(["process", "images", str(tmp_path / "photos"), "--out", str(tmp_path / "file")], capsys)
    err = _cli_error(["process", "images", str(tmp_path / "photos"), "--out", str(tmp_path / "photos"), "--force"], capsys)
    assert "would replace the input" in err


def test_a_failure_midway_leaves_no_scene_and_keeps_the_old_one(tmp_path, monkeypatch) -> None:
    _noise_images(tmp_path / "photos", 3)

    def boom(*args, **kwargs):
        raise NgpError("mapping failed (simulated)")

    monkeypatch.setattr(pipeline, "run_sfm", boom)
    with pytest.raises(NgpError, match="simulated"):
        pipeline.process_images(tmp_path / "photos", tmp_path / "scene", progress=False)
    _nothing_left(tmp_path / "scene")
    old = tmp_path / "old"
    old.mkdir()
    (old / "transforms.json").write_text("{}")
    with pytest.raises(NgpError, match="simulated"):
        pipeline.process_images(tmp_path / "photos", old, force=True, progress=False)
    assert (old / "transforms.json").read_text() == "{}"
    assert not list(tmp_path.glob(".old.*"))


def test_exif_orientation_is_applied(tmp_path) -> None:
    """A phone photo stored landscape with orientation 6 (rotate 90 clockwise) is written upright."""
    src = tmp_path / "photos"
    src.mkdir()
    pixels = np.zeros((40, 60, 3), np.uint8)
    pixels[:, :10] = 255  # a white band on the stored image's left edge
    img = Image.fromarray(pixels)
    exif = img.getexif()
    exif[0x0112] = 6
    img.save(src / "phone.jpg", exif=exif, quality=95)
    Image.fromarray(pixels).save(src / "plain.png")
    with pytest.warns(UserWarning, match="mixed image sizes"):
        images = prepare_images([src / "phone.jpg", src / "plain.png"], tmp_path / "out", progress=False)
    phone, plain = images
    assert (phone.width, phone.height) == (40, 60) and (plain.width, plain.height) == (60, 40)
    with Image.open(tmp_path / "out" / "phone.jpg") as upright:
        assert upright.size == (40, 60) and upright.getexif().get(0x0112, 1) == 1
        top = np.asarray(upright.convert("L"))[:10].mean()
    assert top > 200  # the left band is now along the top
    assert (tmp_path / "out" / "plain.png").read_bytes() == (src / "plain.png").read_bytes()  # copied as is


def test_help_documents_every_option_with_its_default(capsys) -> None:
    for action in ("images", "video", "colmap"):
        with pytest.raises(SystemExit):
            main(["process", action, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "--out" in text
        if action != "colmap":
            for option in ("--matcher", "--camera-model", "--max-side", "--max-features", "--overlap", "--seed"):
                assert option in text
            assert text.count("(default") >= 8
