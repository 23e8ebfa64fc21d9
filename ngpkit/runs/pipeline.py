"""Training a run of any method: read its data, write the run's files, build the task, its
validator and the Trainer; resume one exactly where it stopped."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ngpkit import distributed
from ngpkit.clock import TimeBudget
from ngpkit.distributed import Comm
from ngpkit.progress import phase
from ngpkit.runio import read_json, write_json
from ngpkit.runlock import RunLock
from ngpkit.runs.claim import Claim, claim_new_run, claim_run
from ngpkit.runs.layout import RunInfo, read_environment, read_run, write_run
from ngpkit.runs.open import load_method_data
from ngpkit.runs.scene_file import write_scene
from ngpkit.tasks import Method
from ngpkit.tasks.config import apply_overrides
from ngpkit.tasks.memory import check_training_memory
from ngpkit.tasks.validation import validate_config
from ngpkit.train import Trainer
from ngpkit.train.random_state import RunRandom


def new_run_dir(data_path: str, method: str, root: Path = Path("runs")) -> Path:
    """runs/<data name>-<method>-<time>."""
    return Path(root) / f"{Path(data_path).resolve().stem or 'run'}-{method}-{time.strftime('%Y%m%d-%H%M%S')}"


@dataclass
class TrainSession:
    info: RunInfo
    run_dir: Path
    task: Any
    data: Any  # what method.load_data returned
    trainer: Trainer
    lock: RunLock | None = None  # the run directory's lock (one writer per run), released by fit()

    @property
    def scene(self):
        """Radiance methods: the scene in the method's frame."""
        return getattr(self.task, "scene", None)

    def fit(self) -> dict:
        """Train to the run's limits; on completion the task's final outputs (mesh, image...) are
        written and their figures added to metrics.json. Returns the final metrics ({} when
        interrupted). The run's lock is released at the end (`ngp` keeps it to the command's end)."""
        try:
            summary = self.trainer.fit()
            if not summary:
                return {}
            finish = getattr(self.task, "finish", None)
            extra = finish(self.run_dir) if finish is not None else {}
            if extra:
                summary = {**summary, **extra}
                metrics = read_json(self.run_dir / "metrics.json")
                metrics["final"] = summary
                write_json(self.run_dir / "metrics.json", metrics)
            return summary
        finally:
            if self.lock is not None:
                self.lock.release()


def _validator(method: Method, task, config, budget: TimeBudget):
    """The run's validation (held-out views for radiance fields, under the run's time `budget`,
    else the task's own), announced while it runs: the final validation of a large capture can
    take minutes."""
    if method.family == "radiance":
        from ngpkit.evaluation import ViewValidator

        validate = ViewValidator(task, task.scene, config.loop.val_views, budget=budget)
    else:
        validate = task.validate

    def announced(step: int, out_dir: Path | None) -> dict:
        with phase(f"validating at step {step:,}"):
            return validate(step, out_dir)

    return announced


def run_details(method: Method, config: Any, data: Any, device: torch.device, comm: Comm) -> dict:
    """What a run records beside its config about how it ran: the resolved kernel backend and
    MLP precision, its workers, and the resolution of its images."""
    from ngpkit.ops import get_backend
    from ngpkit.ops.native import load

    backend = get_backend()
    if backend == "auto":
        backend = "native" if device.type == "cpu" and load("composite") is not None else "torch"
    details: dict = {"backend": backend, "device": str(device), **distributed.environment(comm)}
    precision = getattr(getattr(config, "model", None), "precision", None)
    if isinstance(precision, str):
        from ngpkit.ops.mlp import resolve_precision

        details["precision"] = resolve_precision(precision, device)
    if method.family == "radiance":
        cams = data.cameras
        sizes = sorted({(int(w), int(h)) for w, h in zip(cams.width.tolist(), cams.height.tolist())})
        details["resolution"] = ", ".join(f"{w}x{h}" for w, h in sizes)
    elif method.family == "image":
        details["resolution"] = f"{data.width}x{data.height}"
    return details


def start_session(method: Method, config: Any, run_dir: Path, device: torch.device | str = "cpu",
                  preset: str | None = None, ablations: list[str] | None = None,
                  step_lock: threading.Lock | None = None, comm: Comm | None = None,
                  force: bool = False) -> TrainSession:
    """A new run in `run_dir`: config.json and frame.json written, task built with the initial
    weights drawn from the config's seed. `comm`: the data-parallel workers (default one process).
    The directory is locked first (`ngpkit.runlock`: a second writer stops at once); one that
    already holds something is refused, or with `force` moved aside (`runs.claim`)."""
    started_at = time.perf_counter()  # the run clock counts loading the data
    comm = comm if comm is not None else Comm()
    device = torch.device(device)
    validate_config(config)
    main = comm.is_main  # data-parallel workers: rank 0 alone writes the run
    inputs = [Path(config.data.path)] if getattr(config.data, "path", None) else []
    claim = claim_new_run(Path(run_dir), inputs, force) if main else None
    try:
        return _started(method, config, Path(run_dir), device, preset, ablations, step_lock, comm, started_at, claim)
    except BaseException:
        if claim is not None:  # a run that never started (a full disk, a failed build) leaves no directory behind
            claim.undo()
        raise


def _started(method: Method, config: Any, run_dir: Path, device: torch.device, preset: str | None,
             ablations: list[str] | None, step_lock: threading.Lock | None, comm: Comm, started_at: float,
             claim: Claim | None) -> TrainSession:
    data = load_method_data(method, config)
    config = method.settle(config, data)  # what the data decides (Instant-NGP's `sampler:auto`), saved as such
    check_training_memory(method.name, config, data, device)  # before anything is allocated or written
    info = RunInfo(method, config, method.data_record(config, data), preset, list(ablations or []))
    main = comm.is_main
    if main and method.family == "radiance":
        write_scene(run_dir, data)  # render / export / view reopen the run from it, without the images
    if main:
        write_run(run_dir, info, {**run_details(method, config, data, device, comm),
                                  "started": time.strftime("%Y-%m-%d %H:%M:%S")})
    rng = RunRandom(config.loop.seed)  # the run's one seeding: the initial weights and every draw after
    with rng.initial_weights():
        task = method.build(config, data, info.data_record, device, comm)
    trainer = Trainer(task, config.loop, config.optim, run_dir, step_lock=step_lock, started_at=started_at, comm=comm,
                      rng=rng)
    trainer.validator = _validator(method, task, config, trainer.budget)  # timed on the run's clock
    return TrainSession(info, run_dir, task, data, trainer, claim.lock if claim is not None else None)


def resume_session(run_dir: Path, device: torch.device | str = "cpu", overrides: dict | None = None,
                   step_lock: threading.Lock | None = None, comm: Comm | None = None) -> TrainSession:
    """Reopen a run and restore its step, weights, optimizer and RNG from the checkpoint;
    `overrides` (dotted keys, e.g. {"loop.steps": 5000}) change its limits."""
    started_at = time.perf_counter()
    comm = comm if comm is not None else Comm()
    device = torch.device(device)
    lock = claim_run(Path(run_dir)) if comm.is_main else None  # one writer per run: before any work
    try:
        return _resumed(Path(run_dir), device, overrides, step_lock, comm, started_at, lock)
    except BaseException:
        if lock is not None:
            lock.release()
        raise


def _resumed(run_dir: Path, device: torch.device, overrides: dict | None, step_lock: threading.Lock | None,
             comm: Comm, started_at: float, lock: RunLock | None) -> TrainSession:
    info = read_run(run_dir)
    if overrides:
        info.config = apply_overrides(info.config, overrides)
    data = load_method_data(info.method, info.config)
    rng = RunRandom(info.config.loop.seed)  # the streams the checkpoint then restores
    with rng.initial_weights():
        task = info.method.build(info.config, data, info.data_record, device, comm)
    trainer = Trainer(task, info.config.loop, info.config.optim, Path(run_dir), step_lock=step_lock,
                      started_at=started_at, comm=comm, rng=rng)
    trainer.validator = _validator(info.method, task, info.config, trainer.budget)  # timed on the run's clock
    trainer.resume()
    started = read_environment(Path(run_dir)).get("started")
    if comm.is_main:
        write_run(Path(run_dir), info, {**run_details(info.method, info.config, data, device, comm), "started": started,
                                        "resumed": time.strftime("%Y-%m-%d %H:%M:%S")})
    return TrainSession(info, Path(run_dir), task, data, trainer, lock)
