"""`ngp capture` end to end on a small synthetic video: every stage's outputs, the resume (a
second run skips every stage and touches no file), a changed option redoing only the stages it
affects, one-line errors naming the stage, and DIR/index.html opened from the file system in
headless Chromium (required in CI): its video, metrics, comparison images and the WebGL view of
the textured mesh load from local files, and the canvas shows the mesh."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from browser_support import glb_check, require_browser
from test_process_video import _arc_poses

from ngpkit.cli import main as ngp

ROOT = Path(__file__).resolve().parents[1]
RES, FRAMES = 128, 24
STEPS, VIDEO_FRAMES, VIDEO_RES, FACES, TEXTURE = 200, 6, 64, 2000, 128
TINY = ["--steps", str(STEPS), "--video-frames", str(VIDEO_FRAMES), "--video-res", str(VIDEO_RES), "--mesh-res", "48",
        "--faces", str(FACES), "--texture-size", str(TEXTURE), "--no-progress"]
STAGES = ("process", "train", "eval", "video", "mesh", "page")


def write_video(path: Path) -> Path:
    """An MP4 of the textured synthetic scene along a hand-held-like arc (as the process tests')."""
    import imageio_ffmpeg

    from ngpkit.data.synthetic import render_view

    writer = imageio_ffmpeg.write_frames(str(path), (RES, RES), fps=12, quality=10, macro_block_size=16)
    writer.send(None)
    for pose in _arc_poses(FRAMES):
        writer.send(np.ascontiguousarray(render_view(pose, RES, supersample=1, textured=True)[0][..., :3]))
    writer.close()
    return path


def files_of(folder: Path) -> dict[str, tuple[int, int]]:
    """relative path -> (size, mtime_ns) of every file under `folder` but the lock."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    root = tmp_path_factory.mktemp("capture")
    video = write_video(root / "clip.mp4")
    out = root / "cap"
    assert ngp(["capture", str(video), "--out", str(out), *TINY]) == 0
    return video, out


def record(out: Path) -> dict:
    return json.loads((out / "capture.json").read_text())


def test_every_stage_writes_its_outputs(captured):
    _, out = captured
    stages = record(out)["stages"]
    assert list(stages) == list(STAGES)
    assert all(os.path.lexists(out / f) for s in stages.values() for f in s["outputs"])
    assert (out / "scene" / "transforms.json").is_file() and stages["process"]["summary"]["images_registered"] >= 20
    final = json.loads((out / "run" / "metrics.json").read_text())["final"]
    assert final["step"] == STEPS == stages["train"]["summary"]["step"]
    evaluation = json.loads((out / "eval" / "metrics.json").read_text())
    assert evaluation["held_out"] and evaluation["split"] == "test" and len(evaluation["views"]) == 3  # every 8th
    for view in evaluation["views"]:
        for suffix in ("", "_gt", "_depth", "_compare"):
            assert (out / "eval" / f"{view['name'].replace('/', '_')}{suffix}.png").is_file()
    assert stages["eval"]["summary"]["mean"]["psnr"] == pytest.approx(evaluation["mean"]["psnr"])
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(out / "video.mp4"))
    meta = next(reader)
    assert meta["size"] == (VIDEO_RES, VIDEO_RES) and sum(1 for _ in reader) == VIDEO_FRAMES
    assert stages["video"]["summary"]["path"] == "orbit"  # cameras around the subject
    assert len(json.loads((out / "video.cameras.json").read_text())["frames"]) == VIDEO_FRAMES
    mesh = trimesh.load(out / "mesh.glb", force="mesh", process=False)
    assert 0 < len(mesh.faces) <= 1.1 * FACES and mesh.visual.material.baseColorTexture.size == (TEXTURE, TEXTURE)
    assert not [p for p in out.rglob(".*") if p.name != ".lock"]  # no temporaries left


def test_the_page_is_self_contained(captured):
    _, out = captured
    page = (out / "index.html").read_text()
    assert 'src="video.mp4"' in page and "http" not in page.replace("http-equiv", "")  # no network reference
    for src in re.findall(r'src="([^"]+)"', page):
        assert (out / src).is_file(), src
    psnr = record(out)["stages"]["eval"]["summary"]["mean"]["psnr"]
    assert f"<td>{psnr:.2f}</td>" in page
    assert (out / "glb_viewer.js").read_bytes() == (ROOT / "ngpkit" / "capture" / "glb_viewer.js").read_bytes()
    data = (out / "mesh.glb.js").read_text()
    encoded = re.fullmatch(r'window\.NGP_GLB = "([A-Za-z0-9+/=]+)";\n', data).group(1)
    assert base64.b64decode(encoded) == (out / "mesh.glb").read_bytes()


def test_a_second_run_skips_every_stage_and_touches_nothing(captured, capsys):
    video, out = captured
    before = files_of(out)
    capsys.readouterr()
    assert ngp(["capture", str(video), "--out", str(out), *TINY]) == 0
    err = capsys.readouterr().err
    assert all(f"capture {k}/6 {name}: finished before" in err for k, name in enumerate(STAGES, 1)), err
    assert files_of(out) == before


def test_a_changed_option_redoes_only_the_stages_it_affects(captured, capsys, tmp_path):
    video, out = captured
    before = files_of(out)
    tokens = {name: s["token"] for name, s in record(out)["stages"].items()}
    argv = [a if a != str(VIDEO_FRAMES) else "4" for a in TINY]
    capsys.readouterr()
    assert ngp(["capture", str(video), "--out", str(out), *argv]) == 0
    err = capsys.readouterr().err
    redone = [name for name in STAGES if f"{name}: finished before" not in err]
    assert redone == ["video", "page"], err
    after = record(out)["stages"]
    assert [n for n in STAGES if after[n]["token"] != tokens[n]] == ["video", "page"]
    now = files_of(out)
    assert now["mesh.glb"] == before["mesh.glb"] and now["run/checkpoint.pt"] == before["run/checkpoint.pt"]
    assert now["video.mp4"] != before["video.mp4"] and after["video"]["summary"]["frames"] == 4
    assert ngp(["capture", str(video), "--out", str(out), *TINY]) == 0  # back as it was, for the tests after


def test_a_mesh_too_large_for_memory_is_refused_before_it_starts(captured, capsys, tmp_path):
    video, out = captured
    copy = tmp_path / "cap"
    shutil.copytree(out, copy)
    argv = [a if a != "48" else "20000" for a in TINY]  # --mesh-res 20000: 32 TB of grid
    capsys.readouterr()
    assert ngp(["capture", str(video), "--out", str(copy), *argv]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("ngp: error:")]
    assert len(lines) == 1 and lines[0].startswith("ngp: error: capture 5/6 mesh: the mesh at --mesh-res 20000 needs"), err
    assert "lower --mesh-res" in lines[0] and "Traceback" not in err
    assert "mesh" not in record(copy)["stages"]  # its old record is gone: nothing looks finished


def test_bad_input_is_one_line_naming_the_stage(tmp_path, capsys):
    text = tmp_path / "clip.mp4"
    text.write_text("not a video\n")
    out = tmp_path / "cap"
    assert ngp(["capture", str(text), "--out", str(out), *TINY]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("ngp: error:")]
    assert len(lines) == 1 and lines[0].startswith("ngp: error: capture 1/6 process: ") and "Traceback" not in err
    assert "rerun the same command" in lines[0]
    assert record(out)["stages"] == {} and not (out / "scene").exists()  # nothing looks finished
    photos = tmp_path / "photos"
    photos.mkdir()
    assert ngp(["capture", str(photos), "--out", str(tmp_path / "cap2"), "--frames", "10"]) == 2
    assert "--frames: picks frames of a video" in capsys.readouterr().err
    assert ngp(["capture", str(tmp_path / "missing"), "--out", str(tmp_path / "cap3")]) == 2
    assert "no such video file or folder of photos" in capsys.readouterr().err


def test_the_page_loads_in_headless_chromium(captured):
    require_browser()
    check = glb_check()
    _, out = captured
    with check.browser() as driver:
        driver.get((out / "index.html").as_uri())
        state, status = check.viewer_state(driver)
        assert state == "drawn", status
        video = check.wait_for(lambda: driver.execute_script(
            "var v = document.getElementById('video'); return v.readyState >= 1 || v.error ? "
            "[v.readyState, v.videoWidth, v.videoHeight, v.duration, v.error && v.error.code] : null;"), 60,
            "the video's metadata")
        assert video[4] is None and video[1:3] == [VIDEO_RES, VIDEO_RES] and video[3] > 0, video
        images = driver.execute_script("return Array.from(document.images).map(i => [i.getAttribute('src'), "
                                       "i.complete, i.naturalWidth]);")
        assert len(images) == 9 and all(done and width > 0 for _, done, width in images), images  # 3 views x 3
        table = driver.find_element("id", "metrics").text
        psnr = record(out)["stages"]["eval"]["summary"]["mean"]["psnr"]
        assert f"PSNR (dB) {psnr:.2f}" in table and f"training steps {STEPS}" in table, table
        stats = check.pixel_stats(check.element_shot(driver, driver.find_element("id", "mesh-view")))
        assert stats["covered"] > 0.02 and stats["std"] > 5.0, stats  # the mesh, not a blank canvas


def test_an_interrupted_training_resumes_from_its_checkpoint(captured, tmp_path, capsys):
    import signal
    import subprocess

    from polling import until

    video, _ = captured
    out = tmp_path / "cap"
    argv = ["capture", str(video), "--out", str(out), *TINY]
    proc = subprocess.Popen([sys.executable, "-m", "ngpkit.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    until(lambda: (out / "run" / "metrics.jsonl").is_file(), 120, "the first training step", process=proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("ngp: interrupted (SIGTERM): training stopped with its checkpoint "
                                                   "saved"), err
    assert list(record(out)["stages"]) == ["process"] and (out / "run" / "checkpoint.pt").is_file()
    assert ngp(argv) == 0
    assert "resuming the training run" in capsys.readouterr().out
    assert json.loads((out / "run" / "metrics.json").read_text())["final"]["step"] == STEPS
    assert list(record(out)["stages"]) == list(STAGES)
