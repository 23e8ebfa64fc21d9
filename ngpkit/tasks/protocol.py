"""What the generic training loop and the layers above need from a task (docs/design.md, "Tasks").

`Task` is what `ngpkit.train.Trainer` drives; `RadianceQuery` is the small protocol through which
export and the viewer use a trained radiance field without knowing its internals.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ngpkit.cameras import Cameras, Normalization


@dataclass
class StepOutput:
    loss: torch.Tensor
    log: dict[str, float]  # scalars shown and logged (e.g. psnr of the training batch)
    rays: int = 0
    samples: int = 0
    # True when the task has already accumulated the gradients itself (a batch split into
    # passes that each fit in memory); `loss` is then only logged
    backward_done: bool = False


class Task(Protocol):
    """What the loop needs from a task."""

    def param_groups(self) -> list[dict]:
        """Optimizer parameter groups; a group may set its own 'weight_decay' or 'lr_scale'."""

    def lr_factor(self, step: int, progress: float) -> float:
        """Multiplier of the base learning rate at `step`; `progress` in [0, 1] is the fraction
        of the run's budget (steps or minutes, whichever is nearer its end) already used."""

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput: ...

    def after_step(self, step: int, generator: torch.Generator) -> None:
        """Bookkeeping after the optimizer step (e.g. occupancy-grid updates)."""

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class Validator(Protocol):
    def __call__(self, step: int, out_dir: Path | None) -> dict[str, float]:
        """Metrics on held-out data at `step`; writes renders to out_dir when given."""


class RadianceQuery(Protocol):
    """A trained radiance field as export and the viewer see it."""

    normalization: Normalization  # dataset frame -> the method's frame (undo it to export in the dataset's)

    def query(self, points: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density (N,) and colour (N, 3) at method-frame points seen along unit dirs."""

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the region the field is trained in, method frame."""

    def render_camera(self, cameras: Cameras, index: int, near: float, far: float) -> dict[str, np.ndarray]:
        """rgb (H, W, 3), depth (H, W: distance along each pixel's ray in the DATASET's frame)
        and opacity (H, W) of camera `index` (method frame)."""
