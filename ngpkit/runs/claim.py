"""Claiming a run directory for writing (docs/reliability.md): its lock first, so that a second
writer stops before any work; a new run never lands on an existing one, unless asked to, and then
the existing one is moved aside under a new name, never deleted."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ngpkit import runlock
from ngpkit.errors import RunError
from ngpkit.runs.layout import is_run


def aside_name(run_dir: Path) -> Path:
    """RUN.replaced-YYYYmmdd-HHMMSS beside RUN (with -2, -3, ... when taken)."""
    base = run_dir.with_name(f"{run_dir.name}.replaced-{time.strftime('%Y%m%d-%H%M%S')}")
    candidate, n = base, 1
    while os.path.lexists(candidate):
        n += 1
        candidate = base.with_name(f"{base.name}-{n}")
    return candidate


@dataclass
class Claim:
    """A run directory this process may write: its lock held; `created` when the directory is new
    (removed if the run never starts), `aside` where an existing one was moved (put back then)."""

    run_dir: Path
    lock: runlock.RunLock
    created: bool
    aside: Path | None = None

    def undo(self) -> None:
        """The run did not start: remove what was created and put back what was moved aside."""
        if self.created:
            shutil.rmtree(self.run_dir, ignore_errors=True)
        if self.aside is not None and not os.path.lexists(self.run_dir):
            os.rename(self.aside, self.run_dir)
        self.lock.release()


def _contents(run_dir: Path) -> list[Path]:
    return [p for p in run_dir.iterdir() if p.name != runlock.LOCK_FILE]


def claim_new_run(run_dir: Path, inputs: list[Path], force: bool = False, command: str = "ngp train") -> Claim:
    """Lock `run_dir` for a new run. A folder that holds anything (a finished run, another run's
    files) is refused unless `force`, which renames it aside first (`aside_name`); a folder that
    is or holds one of `inputs` (the dataset) is refused either way."""
    run_dir = Path(run_dir)
    if os.path.lexists(run_dir) and not run_dir.is_dir():
        raise RunError(f"{run_dir}: exists and is not a folder; choose another --out")
    for source in inputs:
        if runlock.inside(source, run_dir):
            raise RunError(f"{run_dir}: holds the input {source}; choose another --out")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = runlock.acquire(run_dir, command)  # a second writer stops here, before any work
    try:
        if not _contents(run_dir):
            return Claim(run_dir, lock, created)
        what = "holds a run" if is_run(run_dir) else "exists and is not empty"
        if not force:
            raise RunError(f"{run_dir}: {what}; --resume {run_dir} continues it, --force moves it aside (renamed, "
                           "nothing deleted) and starts a new run there, or choose another --out")
        # The new folder is made and locked under a hidden name, then renamed into place: at no
        # instant is there an unlocked folder at run_dir that a second writer could take.
        staging = run_dir.with_name(f".{run_dir.name}.claiming-{os.getpid()}")
        staging.mkdir()
        try:
            new_lock = runlock.acquire(staging, command)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        aside = aside_name(run_dir)
        os.rename(run_dir, aside)  # the old lock, still held, moves with it
        runlock.moved(lock, aside)
        print(f"moved the previous {run_dir} aside to {aside} (nothing deleted)", flush=True)
        try:
            os.rename(staging, run_dir)
        except OSError:  # another writer made run_dir in between: it keeps it
            new_lock.release()
            shutil.rmtree(staging, ignore_errors=True)
            raise RunError(f"{run_dir}: another writer started a run there while the previous one was being moved "
                           f"aside to {aside} (nothing deleted); choose another --out") from None
        runlock.moved(new_lock, run_dir)
    except BaseException:
        lock.release()
        raise
    lock.release()
    return Claim(run_dir, new_lock, True, aside)


def claim_run(run_dir: Path, command: str = "ngp train --resume") -> runlock.RunLock:
    """Lock an existing run directory to write into it (resume it)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run directory")
    return runlock.acquire(run_dir, command)
