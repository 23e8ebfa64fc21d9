"""`ngp process` off a terminal (a redirected log, a pipe, a cluster job): every stage prints plain
lines, never tqdm's carriage-return updates (docs/design.md's rule for the training log)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.process import mapping
from ngpkit.process.frames import extract_frames


def _noise_images(folder: Path, count: int) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(count):
        Image.fromarray(rng.integers(0, 256, (72, 96, 3), dtype=np.uint8)).save(folder / f"img_{k:02d}.png")


def test_process_images_into_a_log_file_prints_plain_lines(tmp_path) -> None:
    """The images, features and matching stages run (the noise then fails to map, with one error
    line), their progress in a redirected stderr is one line each and holds no carriage return."""
    _noise_images(tmp_path / "noise", 5)
    log = tmp_path / "log.txt"
    with open(log, "w") as stderr:
        done = subprocess.run([sys.executable, "-m", "ngpkit", "process", "images", str(tmp_path / "noise"), "--out",
                               str(tmp_path / "scene")], stdout=subprocess.DEVNULL, stderr=stderr, timeout=300)
    assert done.returncode == 2
    text = log.read_text()
    assert "\r" not in text
    lines = text.splitlines()
    for stage in ("images: 5/5 img", "features: 5/5 img", "matching: 10/10 pair"):
        assert any(line.startswith(stage) for line in lines), (stage, lines)
    assert lines[-1].startswith("ngp: error: ")


def test_frames_and_mapping_bars_off_a_terminal(tmp_path, monkeypatch) -> None:
    """The video's frame bar and the mapper's bar (its count set directly, with a postfix) print
    plain lines into a file."""
    import imageio_ffmpeg

    video = tmp_path / "clip.mp4"
    writer = imageio_ffmpeg.write_frames(str(video), (32, 32), fps=10, macro_block_size=16)
    writer.send(None)
    rng = np.random.default_rng(1)
    for _ in range(12):
        writer.send(np.ascontiguousarray(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)))
    writer.close()
    log = tmp_path / "log.txt"
    with open(log, "w") as stream:
        monkeypatch.setattr(sys, "stderr", stream)
        kept = extract_frames(video, tmp_path / "frames", frames=4, fps=None, max_side=None, progress=True)
        with mapping._bar(10, "mapping (incremental)", True) as shown:
            shown.n = 7
            shown.set_postfix_str("model 1", refresh=False)
            shown.refresh()
    assert len(kept) == 4
    text = log.read_text()
    assert "\r" not in text
    lines = text.splitlines()
    assert any(line.startswith("frames: 12") for line in lines), lines
    assert lines[-1].startswith("mapping (incremental): 7/10 img (model 1), ")
