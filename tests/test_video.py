"""`ngp render --path ...`: MP4 and PNG outputs of a tiny trained run, and the clear errors."""

from __future__ import annotations

import shutil

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image
from tiny_run import make_tiny_run

from ngpkit.cameras.path_file import load_camera_path
from ngpkit.cameras.paths import make_path, path_bounds
from ngpkit.cli import main
from ngpkit.errors import NgpError, RunError
from ngpkit.export.video import Mp4Writer, parse_outputs
from ngpkit.imsave import DepthColors
from ngpkit.runs import open_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("video"))


def test_orbit_mp4_for_each_output_matches_direct_renders(run_dir, tmp_path):
    out = tmp_path / "orbit.mp4"
    rc = main(["render", str(run_dir), "--path", "orbit", "--frames", "6", "--res", "20",
               "--outputs", "rgb,depth,opacity", "--out", str(out), "--no-progress"])
    assert rc == 0
    for name in ("orbit.mp4", "orbit_depth.mp4", "orbit_opacity.mp4"):
        frames = iio.imread(tmp_path / name)
        assert frames.shape == (6, 20, 20, 3), name
    assert (tmp_path / "orbit.cameras.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["orbit.cameras.json", "orbit.mp4", "orbit_depth.mp4",
                                                          "orbit_opacity.mp4"]  # no temporary files left
    # the video holds what the model renders from those cameras (up to H.264 loss)
    opened = open_run(run_dir)
    task, rig = opened.task, opened.scene.rig()
    cams, _ = make_path("orbit", rig, 6, res=20, even=True)
    near, far = path_bounds(rig, cams)
    video = iio.imread(out).astype(np.float64) / 255.0
    for k in (0, 3):
        direct = task.render_camera(cams, k, float(near[k]), float(far[k]))["rgb"]
        assert np.abs(video[k] - direct).mean() < 0.03
    assert np.abs(video[0] - video[3]).mean() > 0.005  # the camera moved, the picture changed


def test_png_frames_for_interp_and_odd_mp4_sizes_are_padded_even(run_dir, tmp_path):
    frames_dir = tmp_path / "frames"
    assert main(["render", str(run_dir), "--path", "interp", "--views", "0,2,4", "--frames", "5",
                 "--width", "18", "--height", "12", "--outputs", "rgb,depth", "--out", str(frames_dir),
                 "--no-progress"]) == 0
    for name in ("rgb", "depth"):
        files = sorted((frames_dir / name).glob("*.png"))
        assert [f.name for f in files] == [f"frame_{k:05d}.png" for k in range(5)]
        assert Image.open(files[0]).size == (18, 12)
    assert (frames_dir / "cameras.json").is_file()
    odd = tmp_path / "odd.mp4"
    assert main(["render", str(run_dir), "--path", "orbit", "--frames", "3", "--width", "21", "--height", "15",
                 "--out", str(odd), "--no-progress"]) == 0
    assert iio.imread(odd).shape == (3, 16, 22, 3)  # yuv420p needs even sizes: rendered at 22x16


def test_saved_camera_path_re_renders_as_file_path(run_dir, tmp_path):
    first = tmp_path / "a.mp4"
    assert main(["render", str(run_dir), "--path", "orbit", "--frames", "4", "--res", "16", "--out", str(first),
                 "--no-progress", "--fps", "12"]) == 0
    second = tmp_path / "b.mp4"
    assert main(["render", str(run_dir), "--path", "file", "--camera-path", str(tmp_path / "a.cameras.json"),
                 "--out", str(second), "--no-progress"]) == 0
    a, b = iio.imread(first), iio.imread(second)
    assert a.shape == b.shape == (4, 16, 16, 3)
    assert iio.immeta(second)["fps"] == pytest.approx(12.0)
    rig = open_run(run_dir).scene.rig()
    cams, fps = load_camera_path(tmp_path / "a.cameras.json", rig)
    assert fps == 12.0 and len(cams) == 4


def test_split_render_still_works(run_dir, tmp_path):
    out = tmp_path / "split"
    assert main(["render", str(run_dir), "--split", "val", "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert any(n.endswith("_depth.png") for n in names) and any(n.endswith("_opacity.png") for n in names)


def test_cli_errors_are_one_line(run_dir, tmp_path, capsys):
    assert main(["render", str(run_dir), "--path", "helix"]) == 2
    assert "unknown camera path 'helix'" in capsys.readouterr().err
    assert main(["render", str(run_dir), "--path", "orbit", "--outputs", "rgb,normals"]) == 2
    assert "unknown output 'normals'" in capsys.readouterr().err
    assert main(["render", str(run_dir), "--path", "orbit", "--out", str(tmp_path / "x.gif")]) == 2
    assert ".mp4 file or a folder" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"frames": [{"position": [0, 0, 4]}]}')
    assert main(["render", str(run_dir), "--path", "file", "--camera-path", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "frames[0]" in err
    assert main(["render", str(run_dir), "--path", "spiral"]) == 2  # an object scene is not forward-facing
    assert "forward-facing" in capsys.readouterr().err


def test_run_without_checkpoint_is_a_clear_error(run_dir, tmp_path, capsys):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / "checkpoint.pt").unlink()
    with pytest.raises(RunError, match="no checkpoint.pt"):
        open_run(copy)
    assert main(["render", str(copy), "--path", "orbit", "--frames", "2"]) == 2
    assert "no checkpoint.pt" in capsys.readouterr().err
    assert not list(copy.glob("*.mp4"))


def test_depth_colours_use_one_range_for_the_whole_path():
    colors = DepthColors()
    opaque = np.ones((4, 4))
    first = np.linspace(2.0, 4.0, 16).reshape(4, 4)
    second = np.linspace(3.2, 9.2, 16).reshape(4, 4)  # another range, sharing depth 3.2
    a, b = colors(first, opaque), colors(second, opaque)
    v1, v2 = 9, 0
    assert first.flat[v1] == pytest.approx(3.2) and second.flat[v2] == pytest.approx(3.2)
    np.testing.assert_allclose(a.reshape(-1, 3)[v1], b.reshape(-1, 3)[v2])
    own_range = DepthColors()(second, opaque)  # what a per-frame range would have shown instead
    assert np.abs(own_range.reshape(-1, 3)[v2] - a.reshape(-1, 3)[v1]).max() > 0.1
    np.testing.assert_allclose(colors(first, np.zeros((4, 4))), 1.0)  # transparent pixels are white


def test_mp4_writer_is_atomic_and_checks_sizes(tmp_path):
    writer = Mp4Writer(tmp_path / "v.mp4", fps=5)
    writer.write(np.zeros((8, 8, 3)))
    with pytest.raises(NgpError, match="frame 1 is 10x8"):
        writer.write(np.zeros((8, 10, 3)))
    assert not (tmp_path / "v.mp4").exists()  # nothing in place until close()
    writer.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(NgpError, match="no frames"):
        Mp4Writer(tmp_path / "empty.mp4", fps=5).close()
    assert list(tmp_path.iterdir()) == []


def test_parse_outputs():
    assert parse_outputs("depth, rgb,depth") == ["depth", "rgb"]
    with pytest.raises(NgpError, match="one or more"):
        parse_outputs(" , ")
