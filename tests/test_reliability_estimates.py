"""Sizes that would exhaust memory or disk are estimated and refused up front, in one line with
the estimate: marching-cubes grids (`ngp export mesh --res`), tiled TIFF renders (`ngp image
render --scale`), camera-path frame counts and their disk (`ngp render --path --frames`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from tiny_run import make_tiny_run

from ngpkit.cli import main as ngp
from ngpkit.commands.render import MAX_PATH_FRAMES, check_path_disk
from ngpkit.errors import DatasetError, NgpError
from ngpkit.export.geometry import mesh_needs
from ngpkit.imageio_utils import check_tiled_tiff
from ngpkit.memory import check_needs

GB = 10**9


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("estimates"), steps=4)


@pytest.fixture(scope="module")
def image_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("image")
    Image.fromarray((np.random.default_rng(0).random((32, 32, 3)) * 255).astype(np.uint8)).save(root / "tiny.png")
    argv = ["image", "fit", str(root / "tiny.png"), "--out", str(root / "run"), "--steps", "2", "--model.n-levels",
            "2", "--log2-T", "8", "--model.n-min", "4", "--sampler.batch", "256", "--no-progress", "--val-every", "0",
            "--model.precision", "fp32"]
    assert ngp(argv) == 0
    return root / "run"


@pytest.fixture
def memory(monkeypatch):
    """This machine has 16 GB available, whatever it really has."""
    monkeypatch.setattr("ngpkit.memory.available_bytes", lambda device="cpu": 16 * GB)


def one_line_error(argv: list[str], capsys) -> str:
    assert ngp(argv) == 2, argv
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.startswith("ngp: error:")]
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


# --- ngp export mesh --res (item 11) -----------------------------------------------------------


def test_mesh_grids_beyond_memory_are_refused_with_the_estimate(run_dir: Path, tmp_path: Path, memory, capsys) -> None:
    out = tmp_path / "m.ply"
    line = one_line_error(["export", "mesh", str(run_dir), "--res", "4096", "--out", str(out)], capsys)
    assert "--res 4096 needs at least 616.9 GB of memory but 16.0 GB is available" in line
    assert "density grid 274.9 GB (--res 4096: 68,719,476,736 float32 points)" in line and "lower --res" in line
    line = one_line_error(["export", "mesh", str(run_dir), "--res", "1400", "--out", str(out)], capsys)
    assert "--res 1400 needs at least" in line and "density grid 11.0 GB" in line
    assert not out.exists()


def test_the_mesh_estimate_is_printed_before_extracting(run_dir: Path, tmp_path: Path, capsys) -> None:
    ngp(["export", "mesh", str(run_dir), "--res", "8", "--threshold", "0.01", "--out", str(tmp_path / "m.ply")])
    assert "--res 8: about" in capsys.readouterr().out
    total = sum(n.bytes for n in mesh_needs(1400))
    assert 22 * GB < total < 40 * GB  # the grid twice (11 GB each) and the surface's buffers
    check_needs(mesh_needs(1400), "--res 1400", available=64 * GB)  # fits a larger machine


# --- ngp image render --scale (item 12) --------------------------------------------------------


def test_a_tiff_too_large_for_memory_is_refused(image_run: Path, tmp_path: Path, memory, capsys) -> None:
    out = tmp_path / "x.tif"
    line = one_line_error(["image", "render", str(image_run), "--scale", "1e6", "--out", str(out)], capsys)
    assert f"{out} needs at least 750.0 GB of memory" in line
    assert "TIFF tile index 750.0 GB (32000000x32000000 in 15,625,000,000 tiles of 256x256)" in line
    for scale in ("inf", "nan", "-1"):
        assert "--scale must be a positive number" in one_line_error(
            ["image", "render", str(image_run), "--scale", scale, "--out", str(out)], capsys)
    assert not out.exists()


def test_tiff_sizes_and_disk_are_checked(tmp_path: Path) -> None:
    out = tmp_path / "x.tif"
    with pytest.raises(DatasetError, match="exceeds TIFF's largest image"):
        check_tiled_tiff(out, 1 << 33, 8, np.uint8, available=10**15, free_disk=10**15)
    with pytest.raises(DatasetError, match=r"takes at least 2\.9 GB on disk even at deflate's best compression, "
                                           r"and 1\.0 GB is free"):
        check_tiled_tiff(out, 10**6, 10**6, np.uint8, available=10**12, free_disk=GB)
    check_tiled_tiff(out, 4096, 4096, np.uint8, available=GB, free_disk=GB)
    assert ngp(["image", "render", str(tmp_path / "none"), "--scale", "2", "--out", str(out)]) == 2


# --- ngp render --path --frames (item 15) ------------------------------------------------------


def test_ten_million_frames_are_refused_without_the_option(run_dir: Path, capsys) -> None:
    line = one_line_error(["render", str(run_dir), "--path", "orbit", "--frames", "10000000"], capsys)
    assert "a camera path of 10,000,000 frames (92.6 hours of video at 30 fps)" in line
    assert f"more than {MAX_PATH_FRAMES:,}" in line and "--allow-many-frames" in line
    assert not (run_dir / "render_orbit.mp4").exists()


def test_the_disk_a_path_takes_is_estimated(run_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "o.mp4"
    line = one_line_error(["render", str(run_dir), "--path", "orbit", "--frames", "10000000", "--allow-many-frames",
                           "--res", "4000", "--out", str(out)], capsys)
    assert "10,000,000 frames of 4000x4000" in line and "TB on disk" in line and "is free" in line
    with pytest.raises(NgpError, match=r"about 2\.0 GB on disk, 1\.0 GB is free"):
        check_path_disk(out, False, 1000, 1000, 1000, 1, 30.0, free=GB)
    assert check_path_disk(out, True, 1000, 1000, 1000, 1, 30.0, free=GB).endswith("about 200.0 MB on disk")
    assert ngp(["render", str(run_dir), "--path", "orbit", "--frames", "2", "--no-progress", "--out", str(out)]) == 0
    assert "rendering 2 frames of 24x24 (0.0 min at 30 fps)" in capsys.readouterr().out and out.is_file()


def test_the_path_estimate_is_printed_before_the_poses_are_sampled(run_dir: Path, tmp_path: Path, capsys,
                                                                    monkeypatch) -> None:
    """With --allow-many-frames a long path takes a while to sample: its estimate comes first."""
    import ngpkit.cameras.paths as paths

    seen = []

    def make_path(*args, **kwargs):
        seen.append(capsys.readouterr().out)
        raise NgpError("stopped after the estimate")

    monkeypatch.setattr(paths, "make_path", make_path)
    assert ngp(["render", str(run_dir), "--path", "orbit", "--frames", "200000", "--allow-many-frames",
                "--out", str(tmp_path / "long.mp4")]) == 2
    assert len(seen) == 1 and "rendering 200,000 frames of 24x24" in seen[0]
