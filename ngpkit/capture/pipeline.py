"""`ngp capture` end to end: the stages in order, each skipped when DIR/capture.json records it
finished with the same inputs, with one display over them and one-line errors naming the stage.

The capture folder is locked for the whole run (`ngpkit.runlock`: one writer per folder), and so
is the training run inside it while a stage writes into it.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

from ngpkit import runlock
from ngpkit.capture.options import CaptureOptions, check_options
from ngpkit.capture.record import CaptureRecord
from ngpkit.capture.stages import STAGES, Capture, Stage
from ngpkit.errors import NgpError
from ngpkit.memory import release_freed_memory
from ngpkit.progress import format_duration, phase, write_line


def renamed(text: str, renames: tuple[tuple[str, str], ...]) -> str:
    """A stage's error with its command's option names replaced by the capture's (--threshold ->
    --mesh-threshold), so that it names what to change in this command."""
    for old, new in renames:
        text = re.sub(rf"(?<![\w-]){re.escape(old)}(?![\w-])", new, text)
    return text


def _failure(label: str, stage: Stage, exc: Exception) -> NgpError:
    if isinstance(exc, OSError):
        reason = exc.strerror or str(exc) or type(exc).__name__
        files = [str(f) for f in (exc.filename, exc.filename2) if f is not None]
        text = f"{' -> '.join(files)}: {reason}" if files else reason
    else:
        text = renamed(str(exc), stage.renames)
    return NgpError(f"{label}: {text} (finished stages are kept: rerun the same command once this is fixed)")


def run_stage(cap: Capture, stage: Stage, k: int, n: int) -> dict:
    """Skip the stage when it finished with the same inputs, else run it; returns its record."""
    label = f"capture {k}/{n} {stage.name}"
    inputs = stage.inputs(cap)
    done = cap.record.finished(stage.name, inputs)
    if done is not None:
        write_line(f"{label}: finished before with these inputs, skipped ({stage.describe(done['summary'])})")
        return done
    key = stage.resume_key(inputs)
    resumable = cap.record.started_with(stage.name, key)
    cap.record.begin(stage.name, key)
    start = time.perf_counter()
    try:
        with phase(f"{label} (capture at {format_duration(time.perf_counter() - cap.started)})", delay=0.0,
                   every=60.0):
            result = stage.run(cap, resumable)
    except (NgpError, OSError) as exc:
        raise _failure(label, stage, exc) from None
    finally:
        release_freed_memory()  # the next stage starts from this one's live memory, not its peak
    entry = cap.record.finish(stage.name, inputs, result.outputs, result.summary, time.perf_counter() - start)
    write_line(f"{label}: {stage.describe(result.summary)}")
    return entry


def run_capture(options: CaptureOptions) -> dict:
    """Every stage of the capture of `options.source` into `options.out`; returns {stage: its
    record} (inputs, outputs, summary, seconds). Raises NgpError (one line naming the stage) on
    bad input, `CaptureInterrupted` when training stopped for a signal (its checkpoint saved)."""
    options = check_options(options)
    folder = Path(options.out)
    folder.mkdir(parents=True, exist_ok=True)
    with runlock.acquire(folder, "ngp capture"):
        cap = Capture(options, folder, CaptureRecord(folder))
        records = {stage.name: run_stage(cap, stage, k, len(STAGES)) for k, stage in enumerate(STAGES, 1)}
    write_line(f"capture: finished in {format_duration(time.perf_counter() - cap.started)} (this run); open "
               f"{folder / 'index.html'}")
    return records
