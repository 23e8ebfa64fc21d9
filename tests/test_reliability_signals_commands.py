"""Ctrl-C and SIGTERM in every command, not only training (issue 31, item 16): `ngp render`,
`ngp eval`, `ngp export` and `ngp process` stop, remove their temporaries, print one line and exit
130; every temporary has a name of one pattern (`ngpkit.temporaries`), and stale ones that a
killed command left are removed by the next run, while another live process's are kept.

In-process tests send the signal from inside the step it is meant to land in (the handler runs
before the next line, as in test_reliability_signals.py); `ngp process` is signalled from outside,
in a subprocess, while pycolmap works (its logging library installs a SIGTERM handler of its own)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from polling import until
from tiny_run import make_tiny_run

import ngpkit.evaluation.protocol as protocol
import ngpkit.export.video as video
from ngpkit import cli, temporaries

HOLD_TEMPORARY = """
import sys
from pathlib import Path
from ngpkit import temporaries
temporaries.hold(Path(sys.argv[1]))
print("held", flush=True)
sys.stdin.read()
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("signals-commands"), steps=6, res=16, views=6)


def noise_photos(folder: Path, count: int, size: tuple[int, int]) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(count):
        Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).save(folder / f"img_{k:02d}.png")


def signal_on_call(n: int, signum: int, real):
    """`real`, except that its n-th call first sends this process `signum`."""
    calls = []

    def wrapped(*args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            signal.raise_signal(signum)
        return real(*args, **kwargs)

    return wrapped


def temporaries_under(folder: Path) -> list[str]:
    return [str(p) for p in Path(folder).rglob(".*") if temporaries.output_of(p) is not None]


def interrupted_line(capsys, name: str) -> None:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("ngp: ")]
    assert lines == [lines[-1]] and lines[-1].startswith(f"ngp: interrupted ({name}): stopped"), err
    assert "Traceback" not in err


def test_sigterm_during_a_video_render_removes_its_temporary_and_exits_130(run, monkeypatch, capsys):
    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(video, "frame_images", signal_on_call(2, signal.SIGTERM, video.frame_images))
    out = run / "render_orbit.mp4"
    assert cli.main(["render", str(run), "--path", "orbit", "--frames", "4", "--res", "16", "--no-progress"]) == 130
    interrupted_line(capsys, "SIGTERM")
    assert not out.exists() and not temporaries_under(run)
    assert signal.getsignal(signal.SIGTERM) == before  # the command's handlers are gone with it


def test_ctrl_c_during_eval_leaves_no_temporaries_and_no_record(run, monkeypatch, capsys):
    monkeypatch.setattr(protocol, "_rendered", signal_on_call(1, signal.SIGINT, protocol._rendered))
    assert cli.main(["eval", str(run), "--no-lpips"]) == 130
    interrupted_line(capsys, "Ctrl-C")
    assert not (run / "evaluations.json").exists() and not temporaries_under(run)


def test_sigterm_while_export_writes_the_mesh_removes_the_half_written_file(run, tmp_path, monkeypatch, capsys):
    out = tmp_path / "mesh.ply"
    monkeypatch.setattr(os, "fsync", signal_on_call(1, signal.SIGTERM, os.fsync))  # the mesh's bytes are in the file
    assert cli.main(["export", "mesh", str(run), "--out", str(out), "--res", "16", "--threshold", "0.5"]) == 130
    interrupted_line(capsys, "SIGTERM")
    assert not out.exists() and not temporaries_under(tmp_path)


def test_a_killed_renders_stale_temporary_goes_and_a_live_one_stays(run, capsys):
    stale = run / ".render_orbit.mp4.k3j2x9q1.tmp.mp4"  # what a render killed with -9 leaves
    live = run / ".render_orbit.mp4.w8e7r6t5.tmp.mp4"  # another process's, still being written
    for path in (stale, live):
        path.write_bytes(b"\0" * 100)
        os.utime(path, (time.time() - 60, time.time() - 60))
    holder = subprocess.Popen([sys.executable, "-c", HOLD_TEMPORARY, str(live)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        assert cli.main(["render", str(run), "--path", "orbit", "--frames", "2", "--res", "16", "--no-progress"]) == 0
        assert not stale.exists() and live.exists() and (run / "render_orbit.mp4").is_file()
        assert f"removed 1 stale temporary of an interrupted command from {run}: {stale.name}" in \
            capsys.readouterr().err
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    live.unlink()


def test_sigterm_during_process_stops_pycolmap_removes_the_scene_temporary_and_exits_130(tmp_path):
    photos = tmp_path / "photos"
    noise_photos(photos, 12, (160, 120))
    out = tmp_path / "scene"
    stale = tmp_path / ".scene.k3j2x9q1.tmp"  # the temporary scene of a process killed with -9
    (stale / "images").mkdir(parents=True)
    os.utime(stale, (time.time() - 60, time.time() - 60))
    proc = subprocess.Popen([sys.executable, "-m", "ngpkit.cli", "process", "images", str(photos), "--out", str(out),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def in_pycolmap() -> bool:  # the COLMAP database exists once feature extraction starts
        return any((tmp / ".work" / "database.db").exists() for tmp in tmp_path.glob(".scene.*.tmp"))

    until(in_pycolmap, 120, "pycolmap's feature extraction", process=proc)
    proc.send_signal(signal.SIGTERM)
    out_text, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out_text, err)
    assert err.strip().splitlines()[-1].startswith("ngp: interrupted (SIGTERM): stopped"), err
    assert "stack trace" not in err and "Traceback" not in err and "Aborted" not in err, err
    assert not out.exists() and not list(tmp_path.glob(".scene.*")), list(tmp_path.iterdir())
    assert stale.name in err  # the stale one was named as it went
