"""The training loop (`Trainer`): steps until the step limit or the time budget, with validation,
checkpoints, the viewer's pause and interruptions between steps.

`max_minutes` is the wall clock of the whole run (docs/training.md; `ngpkit.clock`):
training stops early enough for the final validation and save to fit (the last round's measured
cost is reserved). Training time (`train_seconds`, the steps alone) and the run clock
(`wall_seconds`) are both logged. Validation is the task's own `validate` unless a validator is
given (radiance fields are scored by `ngpkit.evaluation`).

What an interruption costs (docs/reliability.md): checkpoints are written every
`checkpoint_every` steps and every `checkpoint_minutes` of training, atomically, so a crash or
`kill -9` loses at most that much training; signals are `ngpkit.train.signals`. On start and
resume, temporaries of a killed save are removed and metrics.jsonl is cut back to the
checkpoint's step, so no step is logged twice.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path

import torch

from ngpkit.clock import RunClock, TimeBudget, TimeSource, checkpoint_seconds
from ngpkit.distributed import Comm
from ngpkit.errors import RunError
from ngpkit.nonfinite import NonFiniteGuard, TrainingDiverged
from ngpkit.progress import TrainProgress
from ngpkit.runio import CHECKPOINT, load_checkpoint, remove_stale_temporaries, save_checkpoint, to_jsonable, write_json
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import StepOutput, Task, Validator
from ngpkit.train.metrics_log import METRICS_LOG, MetricsLog, Throughput
from ngpkit.train.optimizer import build_optimizer, parameters, set_learning_rate
from ngpkit.train.random_state import RunRandom
from ngpkit.train.schedule import CheckpointSchedule, ValidationSchedule
from ngpkit.train.signals import StopSignals

PAUSE_POLL_SECONDS = 0.05  # how often a paused loop looks at the pause event and at signals


class Trainer:
    """Runs a Task in a run directory; `fit()` trains until a limit, `resume()` restores state first."""

    def __init__(self, task: Task, loop: Loop, optim: Optim, run_dir: Path, validator: Validator | None = None,
                 extra_state: dict | None = None, step_lock: threading.Lock | None = None,
                 started_at: float | None = None, *, comm: Comm | None = None, rng: RunRandom | None = None,
                 clock: TimeSource = time.perf_counter):
        """`validator(step, out_dir)` scores the model (default: the task's `validate`).
        `started_at` (a reading of `clock`, default now): when this session started, so that the
        run clock counts its data loading too. `step_lock` (any lock: a context manager), when
        given, is held during each step and its validation / checkpoint, so another thread (the
        live viewer) can render from the task between steps without races. `comm`: the
        data-parallel workers (`ngpkit.distributed`; default one process): rank 0 alone writes
        and prints. `rng`: the session's random streams, seeded where the task was built
        (default: seeded here from `loop.seed`). `clock`: the time source of every duration and
        of the budget (tests give a fake one)."""
        self.task = task
        self.config = loop
        self.optim_config = optim
        # default: the task's own (image, SDF); radiance tasks have none: their session sets the held-out
        # views' validator once the run's clock exists (`ngpkit.runs.pipeline`)
        self.validator = validator if validator is not None else getattr(task, "validate", None)
        self.run_dir = Path(run_dir)
        self.comm = comm if comm is not None else Comm()
        self.step_lock = step_lock
        self.pause: threading.Event | None = None  # while set, the loop waits between steps (the viewer's pause)
        self.held = threading.Event()  # set while the loop waits on `pause`
        if self.comm.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self.extra_state = extra_state or {}
        self.rng = rng if rng is not None else RunRandom(loop.seed)
        self.generator = self.rng.generator
        self.optimizer = build_optimizer(task, optim)
        self.clock = RunClock(started_at=started_at, source=clock)
        self.budget = TimeBudget(loop.max_minutes, self.clock)
        self.step = 0
        self.train_seconds = 0.0  # the steps alone
        self.samples_seen = 0  # field samples (rays x samples, or points) trained on, for samples/s
        self.nonfinite = NonFiniteGuard()  # steps with a NaN / infinite loss or gradient are skipped
        self.history: list[dict] = []  # validation results with step and time
        self.log = MetricsLog(self.run_dir, loop.tensorboard, self.comm.is_main, self._standing)
        self.checkpoints = CheckpointSchedule(loop, 0.0)
        self.interrupted_by: str | None = None  # set when fit() stopped for a signal ("Ctrl-C", "SIGTERM")
        self._agreed: tuple[bool, float] | None = None  # workers: (limit reached, budget used) agreed at the last step
        self._val_seconds = self._save_seconds = 0.0  # the last validation's and save's cost
        self._saved_step: int | None = None  # the step the checkpoint on disk holds
        removed = remove_stale_temporaries(self.run_dir) if self.comm.is_main else []  # of a process killed while saving
        if removed:
            names = ", ".join(p.name for p in removed[:3]) + (", ..." if len(removed) > 3 else "")
            print(f"removed {len(removed)} temporary file(s) of an interrupted save from {self.run_dir}: {names}",
                  flush=True)

    @property
    def wall_seconds(self) -> float:
        """The run clock: wall seconds of every session so far."""
        return self.clock.elapsed()

    def _standing(self) -> str:
        return "no checkpoint yet" if self._saved_step is None else f"the checkpoint of step {self._saved_step} stands"

    # --- state -----------------------------------------------------------------------------
    def checkpoint_state(self) -> dict:
        return {
            "step": self.step,
            "train_seconds": self.train_seconds,
            "wall_seconds": self.clock.elapsed(),
            "samples_seen": self.samples_seen,
            "task": self.task.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": self.rng.state(),
            "history": json.loads(json.dumps(to_jsonable(self.history))),  # plain numbers (no numpy scalars)
            **self.extra_state,
        }

    def save(self, signals: StopSignals | None = None) -> Path:
        """Write the checkpoint atomically; while `signals` is given, Ctrl-C / SIGTERM wait until it is done."""
        path = self.run_dir / CHECKPOINT
        if not self.comm.is_main:
            return path
        t0 = self.clock.now()
        with signals.deferred() if signals is not None else contextlib.nullcontext():
            save_checkpoint(path, self.checkpoint_state())
        self._save_seconds = self.clock.now() - t0
        self.checkpoints.saved(self.train_seconds)
        self._saved_step = self.step
        return path

    def resume(self) -> None:
        """Restore step, task, optimizer, RNG and the run clock from the run's checkpoint, and cut
        metrics.jsonl back to its step (records of steps after it were lost with the process)."""
        state = load_checkpoint(self.run_dir)
        try:
            self.task.load_state_dict(state["task"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.rng.load_state(state["rng"])
            self.step = int(state["step"])
            self.train_seconds = float(state["train_seconds"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise RunError(f"{self.run_dir / CHECKPOINT}: does not match this run ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:200] if str(exc) else exc!r})") from None
        self.samples_seen = int(state.get("samples_seen", 0))
        self.clock.carry(checkpoint_seconds(state))
        self.history = list(state.get("history", []))
        dropped = self.log.resume_at(self.step)
        if dropped:
            print(f"{self.run_dir / METRICS_LOG}: dropped {dropped} record(s) logged after the checkpoint's step "
                  f"{self.step}", flush=True)
        self._saved_step = self.step

    def validate(self) -> dict[str, float]:
        if not self.comm.is_main:
            return {}
        out_dir = self.run_dir / "val" / f"step_{self.step:06d}"
        t0 = self.clock.now()
        metrics = self.validator(self.step, out_dir)
        self._val_seconds = self.clock.now() - t0
        entry = {"kind": "val", "step": self.step, "train_seconds": round(self.train_seconds, 3),
                 "wall_seconds": round(self.clock.elapsed(), 3), "val_seconds": round(self._val_seconds, 3),
                 **metrics}
        self.history.append(entry)
        self.log.write(entry)
        return metrics

    # --- limits ----------------------------------------------------------------------------
    def budget_used(self) -> float:
        """The fraction of the run's budget used: steps or minutes, whichever is nearer its end."""
        if self._agreed is not None:
            return self._agreed[1]
        return min(max(self.step / max(self.config.steps, 1), self.budget.fraction()), 1.0)

    def _limit_reached(self) -> bool:
        """The step limit, or the time budget less what the final validation and save will take."""
        if self._agreed is not None:
            return self._agreed[0]
        return self.step >= self.config.steps or self.budget.spent()

    def _agree(self, stop: StopSignals) -> None:
        """Data-parallel workers: every one takes the same limit, learning-rate schedule and signal
        decisions at the same step (each measures its own clock)."""
        self._agreed = None
        limit, used, stop.agreed = self.comm.agree_stop(self._limit_reached(), self.budget_used(), stop.local)
        self._agreed = (limit, used)

    # --- loop ------------------------------------------------------------------------------
    def fit(self) -> dict:
        """Train until the step or time limit; returns the final metrics, or {} when interrupted
        (then `interrupted_by` says by what, and the checkpoint holds the last finished step).

        In the main thread, Ctrl-C (SIGINT) and SIGTERM stop at the next step boundary and save; a
        validation in progress is abandoned (it changes nothing); signals during a save wait until
        it is written; a third signal abandons the step in progress without saving (the last
        checkpoint stands)."""
        cfg = self.config
        progress = TrainProgress(cfg.steps, self.step, cfg.progress and self.comm.is_main, self.budget,
                                 cfg.log_seconds, self.history)
        validation = ValidationSchedule(cfg, self.budget, self.train_seconds)
        self.checkpoints = CheckpointSchedule(cfg, self.train_seconds)
        self.interrupted_by = None
        stop = StopSignals(synced=self.comm.distributed)
        params = parameters(self.optimizer)
        if stop.synced:
            self.comm.broadcast_tensors(params, "sharing the initial weights")  # identical on every worker
            self._agree(stop)
        throughput = Throughput()
        in_step = False
        with stop, contextlib.closing(self.log):
            try:
                while not self._limit_reached() and not stop.requested:
                    self._hold_while_paused(stop)
                    if stop.requested:
                        break
                    with self.step_lock or contextlib.nullcontext():
                        in_step = True
                        out, lr, seconds = self._step(params, stop)
                        in_step = False
                        self._report(out, lr, seconds, throughput, progress)
                        if stop.requested:
                            break
                        self._between_steps(stop, validation)
            except KeyboardInterrupt:
                stop.requested = stop.requested or "Ctrl-C"
            finally:
                progress.close()
            return self._finish(stop, in_step)

    def _hold_while_paused(self, stop: StopSignals) -> None:
        """While `pause` is set: no step, and no time on the run clock; a signal still stops."""
        if self.pause is None or not self.pause.is_set():
            return
        with self.clock.paused():
            self.held.set()
            try:
                while self.pause.is_set() and not stop.requested:
                    time.sleep(PAUSE_POLL_SECONDS)
            finally:
                self.held.clear()

    def _step(self, params: list[torch.nn.Parameter], stop: StopSignals) -> tuple[StepOutput, float, float]:
        """One optimizer step: (the task's output, the learning rate, the step's seconds)."""
        t0 = self.clock.now()
        lr = set_learning_rate(self.optimizer, self.optim_config.lr, self.task.lr_factor(self.step, self.budget_used()))
        self.optimizer.zero_grad(set_to_none=True)
        out = self.task.train_step(self.step, self.generator)
        if not out.backward_done:
            out.loss.backward()
        if stop.synced:  # the global batch's gradient, and its figures
            out.rays, loss, out.samples = self.comm.average_gradients(params, out.rays, float(out.loss.detach()),
                                                                      out.samples)
            out.loss = torch.tensor(loss)
        try:
            finite = self.nonfinite.ok(self.step + 1, out.loss, params)
        except TrainingDiverged:
            self.save(stop)  # the weights of the last finite update
            raise
        if finite:
            self.optimizer.step()
        self.step += 1
        self.task.after_step(self.step, self.generator)
        if stop.synced:
            self._agree(stop)
        seconds = self.clock.now() - t0
        self.train_seconds += seconds
        return out, lr, seconds

    def _report(self, out: StepOutput, lr: float, seconds: float, throughput: Throughput,
                progress: TrainProgress) -> None:
        """Count the step; every `log_every` steps (and the first) write its record."""
        throughput.add(out.rays, seconds)
        self.samples_seen += out.samples
        if self.step % self.config.log_every == 0 or self.step == 1:
            record = {"kind": "train", "step": self.step, "train_seconds": round(self.train_seconds, 3),
                      "loss": float(out.loss.detach()), "lr": lr, "rays_per_s": throughput.take(),
                      "samples": out.samples, **out.log}
            if self.nonfinite.skipped:
                record["skipped_steps"] = self.nonfinite.skipped
            self.log.write(record)
            progress.logged(record)
        progress.stepped(self.budget_used())

    def _between_steps(self, stop: StopSignals, validation: ValidationSchedule) -> None:
        """A validation and a checkpoint when due (neither once a limit is reached: the final ones follow)."""
        if not self._limit_reached() and validation.due(self.step, self.train_seconds, self._val_seconds):
            with stop.deferred() if stop.synced else stop.abandoning():  # the others wait
                self.validate()
            validation.done(self.train_seconds)
        if not self._limit_reached() and self.checkpoints.due(self.step, self.train_seconds):
            self.save(stop)
        self.budget.reserve = self._val_seconds + self._save_seconds  # the final ones will cost as much

    def _finish(self, stop: StopSignals, in_step: bool) -> dict:
        """After the loop: the final save and validation, or what a signal left."""
        if stop.requested:
            return self._stopped(stop, in_step)
        self.save(stop)
        if stop.requested:  # arrived during the final save, which finished first
            return self._stopped(stop, False, saved=True)
        try:
            with self.step_lock or contextlib.nullcontext(), stop.abandoning():
                final = self.validate()
        except KeyboardInterrupt:
            stop.requested = stop.requested or "Ctrl-C"
            return self._stopped(stop, False, saved=True)
        summary = {"step": self.step, "train_seconds": self.train_seconds, "wall_seconds": self.clock.elapsed(),
                   "samples_per_s": self.samples_seen / max(self.train_seconds, 1e-9), **final}
        with stop.deferred():
            if self.comm.is_main:
                write_json(self.run_dir / "metrics.json", {"final": summary, "history": self.history})
        return summary

    def _stopped(self, stop: StopSignals, in_step: bool, saved: bool = False) -> dict:
        """After a signal: save (unless a step was abandoned half done) and say what happened."""
        self.interrupted_by = stop.requested
        checkpoint = self.run_dir / CHECKPOINT
        if in_step:
            standing = "no checkpoint was saved" if self._saved_step is None else self._standing()
            print(f"{stop.requested}: abandoned step {self.step + 1} without saving ({standing})", flush=True)
            return {}
        if not saved:
            self.save(stop)
        print(f"{stop.requested}: stopped at step {self.step}; checkpoint saved to {checkpoint} "
              f"(continue with: ngp train --resume {self.run_dir})", flush=True)
        return {}
