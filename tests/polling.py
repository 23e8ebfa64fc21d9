"""Waiting for state that another process (or a server's thread) changes without telling the test:
a file it writes, a socket's state. The condition orders the test, not a duration: it is polled
until true or until `timeout`, which only bounds a failure."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
POLL_SECONDS = 0.02


def until(condition: Callable[[], T], timeout: float = 60.0, what: str = "condition",
          process: subprocess.Popen | None = None) -> T:
    """`condition()` once it is true; an AssertionError after `timeout` seconds, or as soon as
    `process` (the one expected to bring it about) has ended."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if process is not None and process.poll() is not None:
            out, err = process.communicate()
            raise AssertionError(f"the process ended (status {process.returncode}) before {what}: "
                                 f"{str(out or '')[-2000:]}{str(err or '')[-2000:]}")
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(POLL_SECONDS)
