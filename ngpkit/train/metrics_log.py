"""The run's metrics log: one JSON record a line in RUN/metrics.jsonl and the same numbers in
TensorBoard (RUN/tb); on resume it is cut back to the checkpoint's step, so no step is logged twice.
Data-parallel workers other than rank 0 write nothing."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from ngpkit.errors import NgpError
from ngpkit.runio import truncate_jsonl

METRICS_LOG = "metrics.jsonl"


class MetricsLog:
    """Appends records to `run_dir`/metrics.jsonl (and TensorBoard when `tensorboard`).
    `standing()` says which checkpoint stands, for the message of a write that fails."""

    def __init__(self, run_dir: Path, tensorboard: bool, enabled: bool, standing: Callable[[], str]):
        self.path = Path(run_dir) / METRICS_LOG
        self.tensorboard, self.enabled, self.standing = tensorboard, enabled, standing
        self._writer = None
        self._purge_step: int | None = None  # TensorBoard: hide events logged after the checkpoint

    def resume_at(self, step: int) -> int:
        """Drop the records of steps after `step` (lost with the process that logged them); returns
        how many were dropped."""
        self._purge_step = step + 1
        return truncate_jsonl(self.path, step) if self.enabled else 0

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        try:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")
        except OSError as exc:  # a full disk: stop here, the last checkpoint stands
            raise NgpError(f"{self.path}: cannot write: {exc.strerror or exc}; training stopped "
                           f"({self.standing()})") from exc
        if self.tensorboard:
            self._scalars(record)

    def _scalars(self, record: dict) -> None:
        if self._writer is None:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(self.path.parent / "tb"), purge_step=self._purge_step)
            except ImportError:
                self.tensorboard = False
                return
        prefix = record.get("kind", "train")
        for key, value in record.items():
            if isinstance(value, (int, float)) and key not in ("step", "kind"):
                self._writer.add_scalar(f"{prefix}/{key}", value, record["step"])

    def close(self) -> None:
        """Close the TensorBoard writer (a later record opens it again)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class Throughput:
    """Rays and step seconds since the last train record, for its rays/s."""

    def __init__(self) -> None:
        self.rays, self.seconds = 0, 0.0

    def add(self, rays: int, seconds: float) -> None:
        self.rays += rays
        self.seconds += seconds

    def take(self) -> float:
        """Rays per second of the window, which starts again."""
        rate = self.rays / max(self.seconds, 1e-9)
        self.rays, self.seconds = 0, 0.0
        return rate
