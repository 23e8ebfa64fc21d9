"""Ctrl-C and SIGTERM during training (docs/reliability.md): they stop the loop at the next step
boundary and it saves; a save is never interrupted (signals during it wait until it is written); a
second signal does not abort, the third abandons the step in progress without saving; a
validation, which changes no training state, is abandoned at once."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator

_SIGNAL_NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}
ABORT_AFTER = 3  # the signal that abandons a step in progress (the first two only stop and save)


def _say(text: str) -> None:
    """Write to stderr's file descriptor directly: safe inside a signal handler (print could
    re-enter a buffered stream the interrupted code was writing to)."""
    try:
        os.write(2, (text + "\n").encode())
    except OSError:
        pass


class StopSignals:
    """While entered in the main thread, SIGINT and SIGTERM set `requested` (to "Ctrl-C" or
    "SIGTERM") instead of killing the process; the previous handlers come back on exit. What a
    signal does then depends on what the loop is doing:

    - in a step (the default): nothing more until the step ends; the `ABORT_AFTER`-th signal
      raises KeyboardInterrupt, abandoning the step;
    - inside `deferred()` (a save): nothing, whatever the count: the save always finishes;
    - inside `abandoning()` (a validation, which changes no training state): KeyboardInterrupt
      at once.

    Outside the main thread it installs nothing (Python delivers signals to the main thread)."""

    def __init__(self, synced: bool = False) -> None:
        self.local: str | None = None  # the signal this process got
        self.synced = synced  # data-parallel workers: `requested` is what all agreed at the last step
        self.agreed: str | None = None
        self.count = 0
        self._mode = "step"
        self._previous: dict[int, Callable | int | None] = {}

    def _handle(self, signum: int, frame) -> None:
        name = _SIGNAL_NAMES.get(signum, f"signal {signum}")
        self.count += 1
        first = self.local is None
        if first:
            self.local = name
        if self._mode == "save":
            _say(f"\n{name}: writing the checkpoint; stopping as soon as it is saved")
            return
        if self._mode == "abandon":
            _say(f"\n{name}: abandoning the validation, saving a checkpoint and stopping")
            raise KeyboardInterrupt
        if self.count >= ABORT_AFTER:
            _say(f"\n{name} again: abandoning the step in progress without saving")
            raise KeyboardInterrupt
        left = ABORT_AFTER - self.count
        _say(f"\n{name}: {'stopping' if first else 'still stopping'} after this step and saving a checkpoint "
             f"({left} more to abandon the step without saving)")

    @property
    def requested(self) -> str | None:
        return self.agreed if self.synced else self.local

    @requested.setter
    def requested(self, value: str | None) -> None:
        self.local = self.agreed = value

    @contextlib.contextmanager
    def _in(self, mode: str) -> Iterator[None]:
        previous, self._mode = self._mode, mode
        try:
            yield
        finally:
            self._mode = previous

    def deferred(self):
        """Signals wait until the block is done (it always finishes)."""
        return self._in("save")

    def abandoning(self):
        """A signal raises KeyboardInterrupt in the block (for work that changes no state)."""
        return self._in("abandon")

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for signum in _SIGNAL_NAMES:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}
