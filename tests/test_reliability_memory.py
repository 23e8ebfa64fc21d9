"""Sizes a config or a file can ask for are checked before any work, with the estimate in the
message: hash tables (`--set log2_T=30`), grids, batches, camera paths (frame size, fps,
frame count)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from ngpkit import cli
from ngpkit.cameras.path_file import load_camera_path
from ngpkit.cameras.paths import H264_MAX_SIDE, check_path_size, make_path
from ngpkit.data import load_scene
from ngpkit.data.synthetic import generate
from ngpkit.encodings.hashgrid import HashGridEncoding
from ngpkit.errors import NgpError
from ngpkit.memory import Need, check_needs, format_bytes
from ngpkit.tasks import METHOD_NAMES, build_config, get_method
from ngpkit.tasks.memory import TRAINING, check_training_memory, grid_entries, training_needs

GB = 10**9


@pytest.mark.parametrize("dim, levels, log2_T, n_max, kind", [
    (3, 8, 12, 256, "hash"), (2, 6, 10, 300, "hash"), (3, 4, 30, 32, "dense"), (3, 1, 14, 16, "hash")])
def test_grid_estimate_is_the_allocated_table(dim, levels, log2_T, n_max, kind):
    enc = HashGridEncoding(dim=dim, n_levels=levels, n_features=2, log2_T=log2_T, n_min=16, n_max=n_max, kind=kind)
    assert grid_entries(dim, levels, 2, log2_T, 16, n_max, kind) == enc.table.shape[0]


def test_every_method_has_an_estimator_and_defaults_are_lower_bounds():
    assert set(TRAINING) == set(METHOD_NAMES)
    for name in METHOD_NAMES:
        total = sum(n.bytes for n in training_needs(name, get_method(name).default_config()))
        # NeRF's default is the paper's configuration, measured at a 6.7 GB peak on a CPU (README)
        assert 0 < total < 6.7 * GB, (name, total)


def test_log2_T_30_is_refused_with_the_estimate():
    config = build_config(get_method("ngp"), overrides={"log2_T": 30})
    table = grid_entries(3, 16, 2, 30, 16, 2048) * 2 * 4  # the 31.8 GB the allocator was asked for
    assert 31 * GB < table < 32 * GB
    with pytest.raises(NgpError) as err:
        check_training_memory("ngp", config, None, "cpu", available=64 * GB)
    message = str(err.value)
    assert message.startswith("training ngp needs at least") and "64.0 GB is available" in message
    assert f"hash-grid table with gradients and Adam's moments {format_bytes(4 * table)}" in message
    assert "model.log2_T=30" in message and "\n" not in message
    check_training_memory("ngp", build_config(get_method("ngp")), None, "cpu", available=64 * GB)  # the default fits


@pytest.mark.parametrize("method, overrides, named", [
    ("ngp", {"sampler": "grid", "sampler.resolution": 8192}, "sampler.resolution=8192"),
    ("nerf", {"width": 200_000}, "MLP weights"),
    ("image", {"batch": 2**36}, "sampler.batch=68719476736"),
    ("sdf", {"mesh_resolution": 20_000}, "eval.mesh_resolution=20000"),
    ("sdf", {"points": 2**37}, "eval.points"),
])
def test_other_sizes_are_refused_by_name(method, overrides, named):
    config = build_config(get_method(method), overrides=overrides)
    with pytest.raises(NgpError, match=named):
        check_training_memory(method, config, None, "cpu", available=64 * GB)


def test_memory_refusal_lists_the_largest_needs():
    needs = [Need("a", 5 * GB, "x=1"), Need("b", 1 * GB), Need("c", 50 * GB, "y=2"), Need("d", 10)]
    check_needs(needs, "job", available=60 * GB)  # 56 GB fit
    with pytest.raises(NgpError, match=r"^job needs at least 56.0 GB of memory but 8.0 GB is available on cpu: "
                                       r"c 50.0 GB \(y=2\); a 5.0 GB \(x=1\); b 1.0 GB; hint$"):
        check_needs(needs, "job", available=8 * GB, hint="hint")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("mem") / "scene", res=16, views=6)


def test_cli_log2_T_30_fails_before_allocating_and_leaves_no_run(scene_dir, tmp_path, capsys):
    run = tmp_path / "run"
    # 64 levels of 2^30 entries: far more than any machine, so the check must refuse it
    assert cli.main(["train", str(scene_dir), "--out", str(run), "--set", "log2_T=30", "--set", "n_levels=64"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("ngp: error:")]
    assert len(err) == 1 and re.search(r"training ngp needs at least \d+\.\d (GB|TB) of memory", err[0])
    assert "model.log2_T=30, model.n_levels=64" in err[0] and not run.exists()


@pytest.fixture(scope="module")
def rig(scene_dir):
    return load_scene(scene_dir).rig()


def _path_file(tmp_path: Path, **top) -> Path:
    path = tmp_path / "path.json"
    frames = [{"position": [4, 0, 1], "look_at": [0, 0, 0], "time": 0.0},
              {"position": [0, 4, 1], "look_at": [0, 0, 0], "time": 4.0}]
    path.write_text(json.dumps({**top, "frames": frames}))
    return path


def test_camera_path_wider_than_h264_is_refused_before_rendering(rig, tmp_path):
    path = _path_file(tmp_path, width=100000, height=64)
    with pytest.raises(NgpError, match=f"100000x64 frames exceed H.264's {H264_MAX_SIDE} pixels a side"):
        load_camera_path(path, rig, even=True)
    cams, _ = load_camera_path(path, rig, frames=2, even=False)  # PNG frames of that size are fine
    assert int(cams.width[0]) == 100000
    with pytest.raises(NgpError, match="one frame's buffers .* [(]100000x100000[)]"):
        load_camera_path(_path_file(tmp_path, width=100000, height=100000), rig, frames=2)


def test_camera_path_fps_1e9_is_refused_with_the_frame_count(rig, tmp_path):
    with pytest.raises(NgpError, match=r"path.json: 4 s of keyframes at fps 1e\+09 needs at least 4.1 TB .*"
                                       r"camera-path poses 4.1 TB \(4,000,000,001 frames\)"):
        load_camera_path(_path_file(tmp_path, fps=1e9), rig)
    cams, fps = load_camera_path(_path_file(tmp_path, fps=2), rig)
    assert len(cams) == 9 and fps == 2


def test_procedural_paths_check_frames_and_size(rig):
    with pytest.raises(NgpError, match="--path orbit needs at least 1.0 TB"):
        make_path("orbit", rig, frames=10**9)
    with pytest.raises(NgpError, match="exceed H.264"):
        make_path("orbit", rig, frames=2, width=20000, height=20, even=True)
    with pytest.raises(NgpError, match="one frame's buffers 6.4 GB"):
        check_path_size(1, 10000, 10000, False, available=GB)


def _resident_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) / 1e3 for line in f if line.startswith("VmRSS"))


def test_freed_heap_memory_goes_back_to_the_system():
    import platform

    import numpy as np

    from ngpkit.memory import release_freed_memory

    blocks = [np.ones(4096) for _ in range(4000)]  # 128 MB in 32 kB blocks: the heap, not mmap
    last = blocks[-1]  # the heap's top stays in use, so free() alone cannot shrink the heap
    del blocks
    before = _resident_mb()
    release_freed_memory()
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert _resident_mb() < before - 64, "malloc_trim returned less than half of the freed 128 MB"
    assert last.sum() == 4096
