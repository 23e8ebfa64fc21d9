"""Temporaries: the hidden files and folders an output is written into before it is renamed into
place (docs/reliability.md).

Every temporary is named `.NAME.RANDOM.tmp` or `.NAME.RANDOM.tmp.EXT` beside its output NAME (EXT
when a writer picks the format from the extension: `.tmp.mp4`, `.tmp.exr`), the one pattern
stale ones are recognised by. While its process lives, a temporary is held: an open descriptor
with an exclusive flock on it, which the kernel drops when the process ends, however it ends. So
a temporary nobody holds was left by a process that died (kill -9, a power cut): the first
temporary a process makes in a folder removes the stale ones there (`remove_stale`), and one
still held, another process's work in progress, is left alone (as is one younger than
`STALE_AFTER_SECONDS`: a temporary is created a moment before it is held). An interrupted
command removes its own (`remove_live`).
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import time
from pathlib import Path

_PATTERN = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]+\.tmp(\.[A-Za-z0-9]+)?$")
STALE_AFTER_SECONDS = 2.0
_held: dict[Path, int] = {}  # this process's live temporaries -> the descriptor holding each
_cleaned: set[Path] = set()  # folders this process has removed stale temporaries from


def temporary_suffix(suffix: str) -> str:
    """The ending a temporary with `suffix` gets: `.tmp`, or `.tmp.EXT` for a writer that needs EXT."""
    return suffix if suffix.startswith(".tmp") else f".tmp{suffix}"


def output_of(path: Path) -> str | None:
    """The output NAME a temporary `.NAME.RANDOM.tmp[.EXT]` belongs to; None for any other name."""
    found = _PATTERN.match(Path(path).name)
    return found.group("name") if found else None


def hold(path: Path) -> None:
    """Mark `path` (a temporary just created by this process) live until `release` or the end of
    the process."""
    path = Path(path)
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # a filesystem without locks: then no process can tell it stale either
        os.close(fd)
        return
    _held[path] = fd


def release(path: Path) -> None:
    """`path` is no longer this process's temporary (renamed into place, or removed)."""
    fd = _held.pop(Path(path), None)
    if fd is not None:
        os.close(fd)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_live() -> list[Path]:
    """Remove every temporary this process still holds (an interrupted command's); returns them."""
    removed = []
    for path in list(_held):
        if os.path.lexists(path):
            _remove(path)
            removed.append(path)
        release(path)
    return removed


def _unheld(path: Path) -> bool:
    """Whether no process holds `path` (taking its lock for a moment to find out)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def remove_stale(folder: Path, once: bool = True) -> list[Path]:
    """Remove the temporaries in `folder` that no live process holds and returns them; with `once`,
    only the first time this process asks about `folder`."""
    folder = Path(folder)
    key = folder.resolve()
    if once and key in _cleaned:
        return []
    _cleaned.add(key)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        path = folder / entry.name
        if output_of(path) is None or path in _held or entry.is_symlink():
            continue
        try:
            young = now - entry.stat().st_mtime < STALE_AFTER_SECONDS
        except OSError:
            continue
        if not young and _unheld(path):
            _remove(path)
            removed.append(path)
    return removed


def forget_cleaned() -> None:
    """A new command starts: it removes the stale temporaries of the folders it writes to again."""
    _cleaned.clear()
