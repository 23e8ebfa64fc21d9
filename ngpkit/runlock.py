"""One writer per run directory (docs/reliability.md): an exclusive lock on RUN/.lock.

The lock is an flock on RUN/.lock, which holds the owner's pid, host, command and start time
while it is held. The kernel drops an flock when its process ends, however it ends, so a lock can
never outlive its owner: a lock file that still names an owner when its lock is free was left
by a process that died (kill -9, a power cut), and the next writer takes it over with a warning.
A second writer finds the lock taken and stops at once with one line naming the owner.

Within one process the lock is re-entrant (training, then its report, then an evaluation may each
take it). While a command runs (`command_scope`, which `ngp` opens around every command) a lock
released by the code stays held until the command ends, so no other writer slips in between a
training session and its report.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ngpkit.errors import RunError

LOCK_FILE = ".lock"
OWNER_WAIT_SECONDS = 1.0  # how long a refused writer waits for the owner to write its name


@dataclass(eq=False)
class _Held:
    fd: int
    count: int  # acquisitions not yet released
    in_scope: bool  # taken while a command scope was open: released when it ends


_held: dict[Path, _Held] = {}  # resolved lock file -> this process's hold on it
_scopes = 0  # open command scopes: releases wait for the outermost to end


def owner_line(owner: dict) -> str:
    """'pid 123 on host h (ngp train, since 2025-01-01 12:00:00)' from a lock file's record."""
    what = ", ".join(str(owner[k]) if k != "since" else f"since {owner[k]}" for k in ("command", "since")
                     if owner.get(k))
    return f"pid {owner.get('pid', '?')} on host {owner.get('host', '?')}" + (f" ({what})" if what else "")


def _read_owner(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 4096).decode(errors="replace").strip()
        owner = json.loads(text) if text else {}
    except (OSError, ValueError):
        return {}
    return owner if isinstance(owner, dict) else {}


def _write_owner(fd: int, command: str) -> None:
    record = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
              "since": time.strftime("%Y-%m-%d %H:%M:%S")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)


def _owner_of_taken(fd: int) -> dict:
    """The record of the process holding the lock; it writes it just after taking the lock, so a
    moment's wait covers a writer that started at the same instant."""
    deadline = time.monotonic() + OWNER_WAIT_SECONDS
    while True:
        owner = _read_owner(fd)
        if owner or time.monotonic() > deadline:
            return owner
        time.sleep(0.02)


class RunLock:
    """This process's hold on a run directory's lock; `release()` once (or use it as a context
    manager)."""

    def __init__(self, key: Path, run_dir: Path):
        self.key, self.run_dir, self.released = key, run_dir, False
        self._hold = _held[key]

    def release(self) -> None:
        if self.released:
            return
        self.released = True
        held = _held.get(self.key)
        if held is not self._hold:  # already dropped at the end of its command
            return
        held.count -= 1
        if held.count <= 0 and not (held.in_scope and _scopes):
            _unlock(self.key)

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _unlock(key: Path) -> None:
    held = _held.pop(key)
    try:
        os.ftruncate(held.fd, 0)  # released cleanly: nothing for the next writer to take over
    except OSError:
        pass
    os.close(held.fd)  # closing the descriptor drops the flock


def acquire(run_dir: Path, command: str) -> RunLock:
    """Take RUN's lock for `command` (e.g. "ngp train"), creating RUN/.lock; RunError naming the
    owner when another process holds it. A lock left by a dead process is taken over with a
    warning on stderr."""
    run_dir = Path(run_dir)
    path = run_dir / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise RunError(f"{path}: cannot create the run's lock ({exc.strerror or exc})") from None
    key = Path(os.path.realpath(path))
    if key in _held:  # this process holds it already
        os.close(fd)
        _held[key].count += 1
        return RunLock(key, run_dir)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        owner = _owner_of_taken(fd)
        os.close(fd)
        who = owner_line(owner) if owner else "another process (it has not written its name yet)"
        raise RunError(f"{run_dir}: in use by {who}: one writer per run; wait for it to end or stop it, or write "
                       "elsewhere") from None
    except OSError as exc:
        os.close(fd)
        raise RunError(f"{path}: cannot lock the run ({exc.strerror or exc}; a filesystem without locks?)") from None
    left = _read_owner(fd)
    if left:
        print(f"warning: {run_dir}: taking over the lock left by {owner_line(left)}, which is no longer running "
              "(it was killed or its machine stopped)", file=sys.stderr, flush=True)
    _write_owner(fd, command)
    _held[key] = _Held(fd, 1, _scopes > 0)
    return RunLock(key, run_dir)


def moved(lock: RunLock, run_dir: Path) -> None:
    """`lock`'s run directory was renamed to `run_dir` (its lock file, and the flock on it, moved
    with it): this process's hold is keyed by the new path, so that the old path is free to be
    locked anew (re-entrancy goes by path: without this, acquiring the old path again would only
    count up the moved hold and lock nothing)."""
    if lock.released or _held.get(lock.key) is not lock._hold:
        return
    key = Path(os.path.realpath(Path(run_dir) / LOCK_FILE))
    _held[key] = _held.pop(lock.key)
    lock.key, lock.run_dir = key, Path(run_dir)


def holds(run_dir: Path) -> bool:
    """Whether this process holds RUN's lock."""
    return Path(os.path.realpath(Path(run_dir) / LOCK_FILE)) in _held


@contextlib.contextmanager
def command_scope() -> Iterator[None]:
    """Locks taken while the block runs are held until it ends, and then all released."""
    global _scopes
    _scopes += 1
    try:
        yield
    finally:
        _scopes -= 1
        if _scopes == 0:
            for key in [k for k, held in _held.items() if held.in_scope]:
                _unlock(key)


def inside(path: Path, run_dir: Path) -> bool:
    """Whether `path` is RUN or lies under it."""
    path, run_dir = Path(os.path.realpath(path)), Path(os.path.realpath(run_dir))
    return path == run_dir or run_dir in path.parents
