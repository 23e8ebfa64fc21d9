"""When the loop validates and saves between steps (the config's `loop` section).

Both count steps and training time (`train_seconds`, the steps alone: a validation does not make
the next one due sooner); a validation is also skipped when its round (as long as the last one)
would not fit in the time budget before the final validation and save (`ngpkit.clock.TimeBudget`).
Neither runs once a limit is reached: the final validation and save follow.
"""

from __future__ import annotations

from ngpkit.clock import TimeBudget
from ngpkit.tasks.config import Loop


def _due(step: int, every: int, seconds: float, since: float, minutes: float | None) -> bool:
    by_steps = bool(every) and step % every == 0
    by_time = bool(minutes) and seconds - since >= minutes * 60.0
    return by_steps or by_time


class ValidationSchedule:
    """Every `val_every` steps and every `val_minutes` of training, while a round fits the budget."""

    def __init__(self, loop: Loop, budget: TimeBudget, train_seconds: float):
        self.loop, self.budget = loop, budget
        self.last = train_seconds  # training seconds at the last validation (or the start)

    def due(self, step: int, train_seconds: float, round_seconds: float) -> bool:
        """Whether to validate after `step`; `round_seconds`: what the last round took."""
        return _due(step, self.loop.val_every, train_seconds, self.last, self.loop.val_minutes) \
            and self.budget.fits(round_seconds)

    def done(self, train_seconds: float) -> None:
        """A round was run at `train_seconds` of training."""
        self.last = train_seconds


class CheckpointSchedule:
    """Every `checkpoint_every` steps and every `checkpoint_minutes` of training."""

    def __init__(self, loop: Loop, train_seconds: float):
        self.loop = loop
        self.last = train_seconds  # training seconds at the last save (or the start)

    def due(self, step: int, train_seconds: float) -> bool:
        return _due(step, self.loop.checkpoint_every, train_seconds, self.last, self.loop.checkpoint_minutes)

    def saved(self, train_seconds: float) -> None:
        self.last = train_seconds
