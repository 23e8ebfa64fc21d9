"""Run directories: atomic writes, configs saved as JSON, checkpoints that survive crashes.

Every output is written to a temporary file beside it and renamed into place, so a crash, a kill
or a full disk never leaves a half-written file and never damages the previous one; a failed
write (ENOSPC, EDQUOT, EIO, ...) is one NgpError naming the file. Checkpoints hold only tensors,
numbers, strings, lists, tuples and dicts (`check_plain`) and are read with
torch.load(weights_only=True), so opening a checkpoint can never run code from it; before that,
the zip CRC32 of every record torch.save wrote is checked (`check_checkpoint_file`), so a damaged,
truncated or empty file is one RunError saying which, never a silently wrong model.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import pickle
import re
import sys
import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from ngpkit import temporaries
from ngpkit.errors import NgpError, RunError

CHECKPOINT = "checkpoint.pt"
TEMP_SUFFIX = ".tmp"


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def temp_sibling(path: Path, suffix: str = ".tmp", directory: bool = False) -> Path:
    """A new, empty temporary file (or folder) beside `path`, on the same filesystem so that
    os.replace onto `path` is atomic, with the permissions a plain open() / mkdir() would give
    (mkstemp and mkdtemp create them private). A suffix starting with ".tmp" makes a temporary
    (`ngpkit.temporaries`): held by this process until released, and stale ones left in the folder
    by dead processes are removed first; any other suffix (".old") is a set-aside, never removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = suffix.startswith(TEMP_SUFFIX)
    if temporary:
        _note_removed(temporaries.remove_stale(path.parent))
    if directory:
        tmp = tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        os.chmod(tmp, 0o777 & ~_UMASK)
    else:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        try:
            os.fchmod(fd, 0o666 & ~_UMASK)
        finally:
            os.close(fd)
    if temporary:
        temporaries.hold(Path(tmp))
    return Path(tmp)


def _note_removed(removed: list[Path]) -> None:
    if removed:
        names = ", ".join(p.name for p in removed[:3]) + (", ..." if len(removed) > 3 else "")
        what = "temporary" if len(removed) == 1 else "temporaries"
        print(f"removed {len(removed)} stale {what} of an interrupted command from {removed[0].parent}: "
              f"{names}", file=sys.stderr, flush=True)


def write_error(path: Path, exc: OSError) -> NgpError:
    """The one-line error for a failed write of `path` (the disk is full, a quota, an I/O error)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    return NgpError(f"{path}: cannot write: {reason} (nothing was replaced; the previous file, if any, is intact)")


@contextmanager
def atomic_output(path: Path, suffix: str = TEMP_SUFFIX) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write; on success it is renamed over `path`, on any
    error it is removed, so `path` is never left half-written. An OSError while writing (a full
    disk) becomes `write_error`."""
    path = Path(path)
    try:
        tmp = temp_sibling(path, temporaries.temporary_suffix(suffix))
    except OSError as exc:
        raise write_error(path, exc) from exc
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise write_error(path, exc) from exc
        raise
    finally:
        temporaries.release(tmp)


def remove_stale_temporaries(directory: Path) -> list[Path]:
    """Delete the temporaries that `temp_sibling` leaves in `directory` when a process is killed
    mid-write (`.checkpoint.pt.<random>.tmp`, `.metrics.json.<random>.tmp`, ...); returns them."""
    removed = []
    for p in sorted(Path(directory).glob(f".*.*{TEMP_SUFFIX}")):
        if p.is_file() and not p.is_symlink():
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename over `path`."""
    with atomic_output(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2) + "\n")


def to_jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: to_jsonable(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def truncate_jsonl(path: Path, step: int) -> int:
    """Keep the records of a JSON-lines log whose "step" is at most `step` (and drop a line a kill
    cut short), atomically; returns how many were dropped. A missing log is left alone."""
    path = Path(path)
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
            keep = isinstance(record, dict) and int(record.get("step", 0)) <= step
        except (json.JSONDecodeError, TypeError, ValueError):
            keep = False
        if keep:
            kept.append(line)
        elif line.strip():
            dropped += 1
    if dropped:
        atomic_write_text(path, "".join(line + "\n" for line in kept))
    return dropped


_PLAIN_LEAVES = (bool, int, float, str, type(None))


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise RunError naming the first value of `obj` that is not a tensor, number, string, None,
    list, tuple or dict with string / integer keys: what torch.load(weights_only=True) reads back.
    (numpy arrays and scalars, dataclasses, functions... are refused, so a save never succeeds
    with something the load would refuse.)"""
    if type(obj) in _PLAIN_LEAVES or type(obj) is torch.Tensor:
        return
    if isinstance(obj, dict):
        for key, value in obj.items():
            if type(key) not in (str, int):
                raise RunError(f"{where}: key {key!r} is a {type(key).__name__}, not a string or integer")
            check_plain(value, f"{where}.{key}")
        return
    if type(obj) in (list, tuple):
        for i, value in enumerate(obj):
            check_plain(value, f"{where}[{i}]")
        return
    raise RunError(f"{where}: a {type(obj).__module__}.{type(obj).__qualname__} cannot be stored in a checkpoint "
                   "(only tensors, numbers, strings, lists and dicts)")


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save into a temporary file (flushed to disk) and rename, so a crash or a full disk never
    leaves a truncated checkpoint and never damages the previous one. `state` must be plain
    (`check_plain`): the checkpoint then holds no code."""
    path = Path(path)
    check_plain(state, f"{path}: state")
    with atomic_output(path) as tmp, open(tmp, "wb", buffering=0) as f:
        sink = _Sink(f)
        try:
            torch.save(state, sink)
        except RuntimeError:
            if sink.error is not None:  # torch's writer reports a failed write as a position mismatch
                raise sink.error from None
            raise
        os.fsync(f.fileno())


class _Sink:
    """The file torch.save writes through: every byte written (short writes retried), and the
    OSError of a failed write kept, since torch's writer turns it into a RuntimeError."""

    def __init__(self, f):
        self._f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        done = 0
        try:
            while done < len(view):
                n = self._f.write(view[done:])
                if not n:
                    raise OSError(errno.EIO, "the file accepted no more bytes")
                done += n
        except OSError as exc:
            self.error = exc
            raise
        return done

    def flush(self) -> None:
        self._f.flush()


def load_checkpoint(run_dir: Path) -> dict:
    """The run's checkpoint, read with weights_only=True: tensors, numbers, strings, lists and dicts
    only. Anything else (a crafted file whose unpickling would run code, a checkpoint of an older
    ngpkit that stored numpy objects) is refused with a RunError; nothing from it is executed."""
    path = Path(run_dir) / CHECKPOINT
    if not Path(run_dir).is_dir():
        raise RunError(f"{run_dir}: not a run directory")
    if not path.is_file():
        raise RunError(f"{run_dir}: no {CHECKPOINT} (the run has not saved a checkpoint yet)")
    check_checkpoint_file(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # torch's weights-only unpickler refused something
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f" ({found.group(1)})" if found else ""
        raise RunError(f"{path}: refusing to load: not a plain checkpoint of tensors, numbers, strings, lists and "
                       f"dicts{what}; ngpkit's checkpoints always are (a crafted or damaged file, or one written "
                       "by an older ngpkit)") from None
    except Exception as exc:
        raise RunError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(state, dict):
        raise RunError(f"{path}: not an ngpkit checkpoint (expected a dict, got a {type(state).__name__})")
    return state


ZIP_MAGIC = b"PK\x03\x04"  # how a zip archive (torch.save's format) begins
ZIP_END = b"PK\x05\x06"  # its end-of-central-directory record, in the last 64 kB + 22 bytes


def check_checkpoint_file(path: Path) -> None:
    """RunError when the checkpoint at `path` is empty, truncated (its zip directory, written
    last, is missing) or damaged (a record fails the CRC32 that torch.save stored for it, checked
    with zipfile); a file that is not a zip at all is left to torch.load's own refusal."""
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise RunError(f"{path}: empty checkpoint (0 bytes): its save never wrote it; resume from a copy, or "
                       "train again")
    with open(path, "rb") as f:
        head = f.read(len(ZIP_MAGIC))
        f.seek(max(0, size - (1 << 16) - 22))
        tail = f.read()
    if head != ZIP_MAGIC:
        return
    if ZIP_END not in tail:
        raise RunError(f"{path}: truncated checkpoint ({size:,} bytes, its end is missing: a copy or download cut "
                       "short); copy it again, or resume from another copy")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()  # reads every record and compares its CRC32
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise RunError(f"{path}: damaged checkpoint: unreadable zip structure ({exc})") from None
    if bad is not None:
        raise RunError(f"{path}: damaged checkpoint: record {bad} fails its CRC32 check (the file changed after it "
                       "was saved: a disk or copy error); resume from another copy, or train again")


def read_json(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise RunError(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RunError(f"{path}: malformed JSON ({exc})") from exc
