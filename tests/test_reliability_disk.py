"""A full disk costs the write that failed, nothing more: one line naming the file (exit 2), the
previous outputs intact, no temporaries and no empty run directory left. The disk is mocked
(every write through ngpkit.runio fails with ENOSPC), and made real with a file-size limit
(RLIMIT_FSIZE: writes past it fail with EFBIG in the kernel, through torch's writer too)."""

from __future__ import annotations

import builtins
import errno
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tiny_run import TINY_NERF, make_tiny_run

import ngpkit.runio as runio
import ngpkit.train.metrics_log as metrics_log
from ngpkit import cli
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.runio import CHECKPOINT, atomic_write_bytes, load_checkpoint, save_checkpoint, write_json

ENOSPC = os.strerror(errno.ENOSPC)


class _FullFile:
    """A file opened for writing on a disk with `room` bytes left."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, data) -> int:
        if len(data) > self._room:
            self._f.write(data[: self._room])
            self._room = 0
            raise OSError(errno.ENOSPC, ENOSPC)
        self._room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def fill_disk(monkeypatch, *modules, room: int = 0) -> None:
    """From now on, files the given modules open for writing fail after `room` bytes."""
    real_open = builtins.open

    def full_open(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        return _FullFile(f, room) if any(c in mode for c in "wax+") else f

    for module in modules or (runio,):
        monkeypatch.setattr(module, "open", full_open, raising=False)


def errors(stderr: str) -> list[str]:
    """The error lines of a command's stderr (progress messages aside); tracebacks are failures."""
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if line.startswith("ngp: error:")]


def no_temporaries(folder: Path) -> bool:
    return not [p for p in Path(folder).rglob("*") if p.name.endswith(".tmp") or ".tmp." in p.name]


def test_a_failed_write_names_the_file_and_keeps_the_previous_one(tmp_path, monkeypatch):
    save_checkpoint(tmp_path / CHECKPOINT, {"step": 7, "task": {"w": torch.ones(1000)}})
    write_json(tmp_path / "metrics.json", {"final": 1})
    before = (tmp_path / CHECKPOINT).read_bytes()
    fill_disk(monkeypatch, room=100)
    with pytest.raises(NgpError, match=f"{CHECKPOINT}: cannot write: {ENOSPC}") as err:
        save_checkpoint(tmp_path / CHECKPOINT, {"step": 8, "task": {"w": torch.zeros(1000)}})
    assert str(tmp_path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(NgpError, match=f"metrics.json: cannot write: {ENOSPC}"):
        write_json(tmp_path / "metrics.json", {"final": 2, "padding": "x" * 1000})
    with pytest.raises(NgpError, match=f"a.png: cannot write: {ENOSPC}"):
        atomic_write_bytes(tmp_path / "a.png", b"\0" * 1000)
    monkeypatch.undo()
    assert (tmp_path / CHECKPOINT).read_bytes() == before and load_checkpoint(tmp_path)["step"] == 7
    assert (tmp_path / "metrics.json").read_text().strip().endswith("}") and not (tmp_path / "a.png").exists()
    assert no_temporaries(tmp_path)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("disk") / "scene", res=16, views=8)


def tiny_args(scene: Path, run: Path, steps: int) -> list[str]:
    sets = [x for k, v in TINY_NERF.items() for x in ("--set", f"{k}={v}")]
    return ["train", str(scene), "--method", "nerf", "--out", str(run), "--steps", str(steps), "--no-progress",
            "--set", "tensorboard=false", "--set", "val_every=0", *sets]


def test_train_on_a_full_disk_is_one_line_and_leaves_no_run_directory(scene, tmp_path, monkeypatch, capsys):
    fill_disk(monkeypatch)
    run = tmp_path / "run"
    assert cli.main(tiny_args(scene, run, 5)) == 2
    err = errors(capsys.readouterr().err)
    assert len(err) == 1 and f"cannot write: {ENOSPC}" in err[0] and str(run) in err[0] and not run.exists()


def test_metrics_log_on_a_full_disk_stops_training_with_the_file_named(scene, tmp_path, monkeypatch, capsys):
    fill_disk(monkeypatch, metrics_log)  # only metrics.jsonl: the run's other files were written
    run = tmp_path / "run"
    assert cli.main(tiny_args(scene, run, 5)) == 2
    assert errors(capsys.readouterr().err) == [f"ngp: error: {run / 'metrics.jsonl'}: cannot write: {ENOSPC}; "
                                               "training stopped (no checkpoint yet)"]


def test_render_and_eval_outputs_on_a_full_disk(tmp_path_factory, monkeypatch, capsys):
    run = make_tiny_run(tmp_path_factory.mktemp("disk-run"), steps=4)
    fill_disk(monkeypatch)
    out = run.parent / "renders"
    assert cli.main(["render", str(run), "--views", "0", "--out", str(out)]) == 2
    assert cli.main(["eval", str(run), "--no-lpips", "--out", str(run.parent / "evaluation")]) == 2
    lines = errors(capsys.readouterr().err)
    assert len(lines) == 2 and all(f"cannot write: {ENOSPC}" in line for line in lines)
    assert "renders" in lines[0] and "evaluation" in lines[1]
    assert no_temporaries(run.parent)


def test_an_unnamed_os_error_is_one_line_too(capsys):
    def fails():
        raise OSError(errno.ENOSPC, ENOSPC, "/some/output.ply")

    assert cli._run(fails) == 2
    assert capsys.readouterr().err == f"ngp: error: /some/output.ply: {ENOSPC}\n"


def _file_size_limit(limit: int):
    def apply():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG instead

    return apply


def test_a_real_write_failure_through_torch_keeps_the_checkpoint(tmp_path_factory):
    run = make_tiny_run(tmp_path_factory.mktemp("fsize"), steps=4)
    before = (run / CHECKPOINT).read_bytes()
    limit = len(before) // 2  # the run's other files are smaller than half a checkpoint
    proc = subprocess.run([sys.executable, "-m", "ngpkit.cli", "train", "--resume", str(run), "--steps", "6",
                           "--no-progress"], capture_output=True, text=True, timeout=300,
                          preexec_fn=_file_size_limit(limit))
    errors = [line for line in proc.stderr.splitlines() if line.startswith("ngp: error:")]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert errors == [f"ngp: error: {run / CHECKPOINT}: cannot write: {os.strerror(errno.EFBIG)} (nothing was "
                      "replaced; the previous file, if any, is intact)"]
    assert (run / CHECKPOINT).read_bytes() == before and no_temporaries(run)
