"""Atomic outputs: written whole or not at all, with ordinary permissions, no temporaries left."""

from __future__ import annotations

import os
import stat

import pytest
import torch

from ngpkit.errors import NgpError, RunError
from ngpkit.runio import atomic_output, atomic_write_bytes, load_checkpoint, save_checkpoint, temp_sibling


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask_022():
    previous = os.umask(0o022)
    yield 0o644
    os.umask(previous)


def test_written_files_get_the_umask_permissions(tmp_path, umask_022):
    atomic_write_bytes(tmp_path / "a.json", b"{}")
    save_checkpoint(tmp_path / "checkpoint.pt", {"step": 3})
    assert _mode(tmp_path / "a.json") == umask_022
    assert _mode(tmp_path / "checkpoint.pt") == umask_022
    assert load_checkpoint(tmp_path)["step"] == 3
    folder = temp_sibling(tmp_path / "scene", directory=True)
    assert folder.parent == tmp_path and _mode(folder) == 0o755
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["a.json", "checkpoint.pt"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_output(target) as tmp:
            tmp.write_bytes(b"half of the new")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    with pytest.raises(RunError, match=r"state\.bad: a builtins\.function cannot be stored"):
        save_checkpoint(target.with_name("c.pt"), {"bad": lambda: None})  # refused before anything is written
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    monkeypatch.setattr(torch, "save", _failing_save)
    with pytest.raises(NgpError, match=r"c\.pt: cannot write: No space left on device \(nothing was replaced"):
        save_checkpoint(target.with_name("c.pt"), {"w": torch.zeros(3)})  # the write itself fails
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def _failing_save(state, f) -> None:
    f.write(b"half a checkpoint")
    raise OSError(28, "No space left on device")
