"""DIR/capture.json: what `ngp capture` has finished, so that a rerun skips it.

Each finished stage is recorded with its inputs (the options it depends on and the tokens of
the stages it builds on), the files it produced (relative to DIR), a summary of what it made,
its seconds and a token of its own, new each time the stage runs. A stage is finished when its
record's inputs equal the ones asked for now and its outputs are all there; otherwise it runs
again, and its new token makes every stage after it that used its outputs run again too. A
stage's record is removed before it starts, so an interrupted stage never looks finished. The
file is replaced atomically after every change.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

from ngpkit.errors import NgpError
from ngpkit.runio import write_json

RECORD = "capture.json"
VERSION = 1


def digest(value: Any) -> str:
    """A short hash of a JSON-able value (sorted keys)."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


class CaptureRecord:
    """DIR/capture.json, read once and rewritten on every change."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / RECORD
        self.data: dict = {"version": VERSION, "stages": {}, "started": {}}
        if self.path.is_file():
            try:
                loaded = json.loads(self.path.read_text())
            except (OSError, ValueError) as exc:
                raise NgpError(f"{self.path}: unreadable ({exc}); remove it to start the capture afresh") from None
            if not isinstance(loaded, dict) or loaded.get("version") != VERSION or \
                    not isinstance(loaded.get("stages"), dict):
                raise NgpError(f"{self.path}: not a capture record of this ngpkit (version {VERSION}); remove it, "
                               "or choose another --out")
            self.data = {"started": {}, **loaded}

    def _save(self) -> None:
        write_json(self.path, self.data)

    def finished(self, stage: str, inputs: dict) -> dict | None:
        """The stage's record when it finished with these inputs and its outputs are all there."""
        entry = self.data["stages"].get(stage)
        if not isinstance(entry, dict) or entry.get("inputs") != json.loads(json.dumps(inputs, default=str)):
            return None
        if not all(os.path.lexists(self.folder / out) for out in entry.get("outputs", [])):
            return None
        return entry

    def token(self, stage: str) -> str | None:
        entry = self.data["stages"].get(stage)
        return entry.get("token") if isinstance(entry, dict) else None

    def begin(self, stage: str, inputs: dict) -> None:
        """The stage starts: its old record goes, and what it starts on is noted (a training run
        interrupted with these inputs can be resumed)."""
        self.data["stages"].pop(stage, None)
        self.data["started"][stage] = digest(inputs)
        self._save()

    def started_with(self, stage: str, inputs: dict) -> bool:
        return self.data["started"].get(stage) == digest(inputs)

    def finish(self, stage: str, inputs: dict, outputs: list[str], summary: dict, seconds: float) -> dict:
        entry = {"inputs": inputs, "outputs": outputs, "summary": summary, "seconds": round(seconds, 2),
                 "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                 "token": digest([inputs, time.time_ns(), os.getpid()])}
        self.data["stages"][stage] = json.loads(json.dumps(entry, default=str))
        self.data["started"].pop(stage, None)
        self._save()
        return self.data["stages"][stage]

    def summary(self, stage: str) -> dict:
        entry = self.data["stages"].get(stage)
        return entry.get("summary", {}) if isinstance(entry, dict) else {}

    def seconds(self, stage: str) -> float | None:
        entry = self.data["stages"].get(stage)
        return entry.get("seconds") if isinstance(entry, dict) else None

    def set_source(self, source: dict) -> None:
        if self.data.get("source") != source:
            self.data["source"] = source
            self._save()
