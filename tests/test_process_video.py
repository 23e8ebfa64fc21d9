"""`ngp process video`: the sharpest frame of each window is kept, and a short textured orbit
video processes into a scene whose poses match the ones it was rendered from."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageFilter

from ngpkit.cli import main
from ngpkit.process.evaluate import pose_errors, read_poses
from ngpkit.process.frames import extract_frames, sharpness

RES, SHARP_FRAMES = 160, 24


def _arc_poses(count: int) -> np.ndarray:
    """OpenGL camera-to-world poses of a hand-held-like path (z up): 200 degrees around the scene
    while rising and closing in, aimed at a wandering point near the origin. (A level circle
    aimed at one point is a critical motion for self-calibration: focal length and camera tilt
    trade off, so the test path avoids it, as a real capture would.)"""
    s = np.linspace(0.0, 1.0, count)
    azim = np.radians(200.0 * s)
    radius, height = 4.2 - 0.6 * s, 0.4 + 2.0 * s
    eye = np.stack([radius * np.cos(azim), radius * np.sin(azim), height], axis=-1)
    target = 0.25 * np.stack([np.sin(5 * s), np.cos(4 * s) - 1.0, np.sin(3 * s)], axis=-1)
    back = (eye - target) / np.linalg.norm(eye - target, axis=-1, keepdims=True)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    c2w = np.tile(np.eye(4), (count, 1, 1))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, np.cross(back, right), back, eye
    return c2w


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """An mp4 of the textured synthetic scene: each sharp frame followed by a blurred copy."""
    import imageio_ffmpeg

    from ngpkit.data.synthetic import render_view

    poses = _arc_poses(SHARP_FRAMES)
    path = tmp_path_factory.mktemp("video") / "orbit.mp4"
    writer = imageio_ffmpeg.write_frames(str(path), (RES, RES), fps=12, quality=10, macro_block_size=16)
    writer.send(None)
    for pose in poses:
        rgb = render_view(pose, RES, supersample=1, textured=True)[0][..., :3]
        blurred = np.asarray(Image.fromarray(rgb).filter(ImageFilter.GaussianBlur(2.5)))
        writer.send(np.ascontiguousarray(rgb))
        writer.send(np.ascontiguousarray(blurred))
    writer.close()
    return path, poses


def test_sharpness_prefers_the_sharp_image() -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    blurred = np.asarray(Image.fromarray(rgb).filter(ImageFilter.GaussianBlur(2)))
    assert sharpness(rgb) > 5 * sharpness(blurred)


def test_sharpest_frame_of_each_window_is_kept(video, tmp_path) -> None:
    path, _ = video
    kept = extract_frames(path, tmp_path / "a", frames=SHARP_FRAMES, fps=None, max_side=None, progress=False)
    assert [f.index for f in kept] == list(range(0, 2 * SHARP_FRAMES, 2))  # never a blurred copy
    assert [f.name for f in kept] == sorted(p.name for p in (tmp_path / "a").iterdir())
    with Image.open(tmp_path / "a" / kept[0].name) as first:
        assert first.size == (RES, RES)
    few = extract_frames(path, tmp_path / "b", frames=None, fps=1.5, max_side=80, progress=False)
    assert len(few) == 6 and all(f.index % 2 == 0 for f in few)  # 4 s of video, one frame per 2/3 s
    with Image.open(tmp_path / "b" / few[0].name) as small:
        assert small.size == (80, 80)


def test_video_processes_into_a_scene_with_the_rendered_poses(video, tmp_path, capsys) -> None:
    path, poses = video
    out = tmp_path / "scene"
    assert main(["process", "video", str(path), "--out", str(out), "--frames", str(SHARP_FRAMES), "--no-progress", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["images_registered"] == SHARP_FRAMES and report["matcher"] == "sequential"
    assert report["cameras"] == 1 and len(report["frames"]) == SHARP_FRAMES
    est = read_poses(out / "transforms.json")
    names = sorted(est)
    errors = pose_errors(np.stack([est[k] for k in names]), poses)
    # Looser than the photo test: 160 px frames matched only with their neighbours drift a
    # little along one sweep, and the centre-only similarity turns that into a common tilt
    # (measured on a 100-degree version of this path: 1.0 deg after it, 0.17 deg after
    # aligning the orientations instead).
    assert errors["rotation_error_deg"]["mean"] < 1.5, errors
    assert errors["centre_error_of_radius_pct"]["mean"] < 1.0, errors
