"""Steps whose loss or gradients are not finite: skipped, counted, and after too many in a row
the end of training with a clear error, instead of NaN weights that train on silently (a real
capture once went NaN at step 1,300 and went on for 1,300 more steps, validating at "inf" dB).

Only the loss and the gradients of the small parameters (the MLPs) are checked: every gradient
reaches the hash tables through the MLPs, so a NaN or infinite one shows in their gradients too,
and checking the tables' millions of entries every step would cost a pass over them."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ngpkit.errors import NgpError

CHECKED_NUMEL = 1 << 20  # parameters up to this size have their gradients checked
MAX_IN_A_ROW = 20  # consecutive non-finite steps that end training


class NonFiniteGuard:
    """`ok(loss, params)` before each optimizer step: False (skip the update) when the loss or a
    checked gradient is NaN or infinite; raises `TrainingDiverged` after `max_in_a_row` such steps
    in a row. The parameters stay those of the last finite update."""

    def __init__(self, max_in_a_row: int = MAX_IN_A_ROW):
        self.max_in_a_row = max_in_a_row
        self.skipped = 0  # skipped steps in all
        self.in_a_row = 0
        self.first_step: int | None = None  # the first step of the current run of skipped ones

    def ok(self, step: int, loss: torch.Tensor, params: Sequence[torch.nn.Parameter]) -> bool:
        grads = [p.grad for p in params if p.grad is not None and p.numel() <= CHECKED_NUMEL]
        finite = bool(torch.isfinite(loss.detach()).all()) and all(bool(torch.isfinite(g).all()) for g in grads)
        if finite:
            self.in_a_row, self.first_step = 0, None
            return True
        self.skipped += 1
        self.in_a_row += 1
        if self.first_step is None:
            self.first_step = step
            print(f"step {step}: the loss or its gradients are not finite (loss {float(loss.detach()):.4g}): the "
                  f"update was skipped", flush=True)
        if self.in_a_row >= self.max_in_a_row:
            raise TrainingDiverged(self.in_a_row, self.first_step)
        return False


class TrainingDiverged(NgpError):
    """Training stopped: its loss or gradients stayed NaN or infinite."""

    def __init__(self, in_a_row: int, first_step: int):
        super().__init__(f"training diverged: the loss or its gradients were not finite for {in_a_row} steps in a "
                         f"row from step {first_step}; the weights before step {first_step} are kept (try a lower "
                         "learning rate, --set optim.lr=...)")
        self.first_step = first_step
