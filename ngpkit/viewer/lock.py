"""`FairLock`: the step lock shared by the Trainer and the viewer's render thread.

A ticket lock: waiters acquire in arrival order (threading.Lock promises no order, and a training
loop that releases and re-acquires at once could keep it for ever), so a frame tile is rendered at
the training loop's next release. A waiter interrupted while queued (Ctrl-C raising
KeyboardInterrupt in the main thread) withdraws its ticket, so the lock keeps working after it.
Waits are sliced (`WAIT_SLICE_S`): Linux may hand a process-directed SIGINT to any thread, and
then nothing wakes a main thread blocked on a lock, so it looks at its pending signals between
slices instead of waiting for a notification that may never come.
"""

from __future__ import annotations

import threading

# Longest uninterrupted wait of a queued thread: how late, at most, a Ctrl-C that the kernel
# delivered to another thread is raised in the main thread while it waits for the lock.
WAIT_SLICE_S = 0.25


class FairLock:
    """A first-come, first-served lock (a context manager, like threading.Lock)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._next = 0  # the next ticket to hand out
        self._serving = 0  # the ticket that holds (or may take) the lock
        self._withdrawn: set[int] = set()  # tickets whose waiter gave up before its turn

    def acquire(self) -> None:
        with self._cond:
            ticket = self._next
            self._next += 1
            self._cond.notify_all()  # for wait_for_waiters
            try:
                while ticket != self._serving:
                    self._cond.wait(WAIT_SLICE_S)
            except BaseException:
                if ticket == self._serving:  # our turn came as we were interrupted: pass it on
                    self._advance()
                else:
                    self._withdrawn.add(ticket)
                raise

    def release(self) -> None:
        with self._cond:
            self._advance()

    def _advance(self) -> None:
        self._serving += 1
        while self._serving in self._withdrawn:
            self._withdrawn.discard(self._serving)
            self._serving += 1
        self._cond.notify_all()

    @property
    def waiting(self) -> int:
        """Threads queued behind the holder."""
        with self._cond:
            return self._queued()

    def _queued(self) -> int:
        return max(self._next - self._serving - 1 - len(self._withdrawn), 0)

    def wait_for_waiters(self, count: int, timeout: float | None = None) -> bool:
        """Block until at least `count` threads are queued behind the holder (or `timeout` seconds
        pass: then False): whoever hands the lock on can know who is in line."""
        with self._cond:
            return self._cond.wait_for(lambda: self._queued() >= count, timeout)

    def __enter__(self) -> FairLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
