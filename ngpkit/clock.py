"""The run clock and the time budget it is measured against: the one meaning of `--max-minutes`.

`RunClock` counts the wall seconds of a whole run: every session from its start (reading the data
included) through training, validation and checkpoints to the final validation and save, summed
over resumed sessions; time the loop is held paused (the viewer's pause) is not counted. It reads
an injectable time source (`time.perf_counter` by default), so tests drive it with a fake one.

`TimeBudget` is `--max-minutes` against that clock: whether it is spent, whether a round of work
still fits before the final validation and save (whose cost, measured last time, is reserved),
and the fraction used (for the learning-rate schedule and the progress line). Training time
(`train_seconds`: the steps alone) is a separate figure, kept for throughput and for the
intervals of validation and checkpoints, never for the budget.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

TimeSource = Callable[[], float]  # seconds from an arbitrary origin, never going back


class RunClock:
    """Wall seconds of the whole run (`elapsed`), from `started_at` (a reading of `source`,
    default now) on top of the seconds earlier sessions `carried`."""

    def __init__(self, carried: float = 0.0, started_at: float | None = None,
                 source: TimeSource = time.perf_counter):
        self.source = source
        self._origin = (source() if started_at is None else started_at) - carried

    def now(self) -> float:
        """The time source's reading (for durations of work: a step, a validation, a save)."""
        return self.source()

    def elapsed(self) -> float:
        """Seconds of the run so far."""
        return self.source() - self._origin

    def carry(self, seconds: float) -> None:
        """Add the seconds of earlier sessions (a resumed run)."""
        self._origin -= seconds

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """Time spent in the block is not counted."""
        start = self.source()
        try:
            yield
        finally:
            self._origin += self.source() - start


def checkpoint_seconds(state: dict) -> float:
    """The run clock a checkpoint holds: `wall_seconds`, or `train_seconds` for checkpoints written
    before the run clock was kept."""
    return float(state.get("wall_seconds", state.get("train_seconds", 0.0)))


@dataclass
class TimeBudget:
    """`max_minutes` (None: no time limit) of the run clock `clock`; `reserve`: seconds kept for
    the final validation and save (the last measured cost of each)."""

    max_minutes: float | None
    clock: RunClock
    reserve: float = 0.0

    @property
    def limit(self) -> float | None:
        """The budget in seconds."""
        return None if self.max_minutes is None else self.max_minutes * 60.0

    def elapsed(self) -> float:
        return self.clock.elapsed()

    def fraction(self) -> float:
        """The share of the budget used (0 without one, at most 1)."""
        limit = self.limit
        return 0.0 if not limit else min(self.elapsed() / limit, 1.0)

    def spent(self) -> bool:
        """No time is left for more training: the final validation and save take the rest."""
        limit = self.limit
        return limit is not None and self.elapsed() + self.reserve >= limit

    def fits(self, seconds: float) -> bool:
        """Whether `seconds` of work (a validation round) fit before the final validation and save."""
        limit = self.limit
        return limit is None or self.elapsed() + self.reserve + seconds < limit
