"""One generic training loop for every task (NeRF, Instant-NGP, image, SDF).

A task owns its model and data and answers a small protocol (`ngpkit.tasks.protocol.Task`); the
loop owns the optimizer (Adam, from the config's `optim` section), learning-rate schedule,
progress bar, logging, validation cadence, wall-clock and step limits (the `loop` section),
checkpoints (atomic), exact resume (same step, optimizer state and RNG) and interruptions.
`max_minutes` is wall-clock for the whole run (README, "Time budgets"): from `started_at` (the
session's start, data loading included) through training, validation and checkpoints to the
final save and validation, summed over resumed sessions; training stops early enough for the
final validation and save to fit (the last round's measured cost is reserved). Paused time (the
viewer's pause) is not counted. Training time and wall time are both logged. Validation is the task's own `validate` unless a validator is given (radiance
fields are scored by `ngpkit.evaluation`).

What an interruption costs (README, "Reliability"): checkpoints are written every
`checkpoint_every` steps and every `checkpoint_minutes` of training, atomically, so a crash or
`kill -9` loses at most that much training. Ctrl-C and SIGTERM stop at the next step boundary
and save; a save is never interrupted (signals during it wait until it is written); a second
signal does not abort, a third abandons the step in progress without saving. On start and
resume, temporaries of a killed save are removed and metrics.jsonl is cut back to the
checkpoint's step, so no step is logged twice.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from ngpkit.distributed import current as current_comm
from ngpkit.errors import NgpError, RunError
from ngpkit.nonfinite import NonFiniteGuard, TrainingDiverged
from ngpkit.progress import TrainProgress
from ngpkit.runio import (
    CHECKPOINT,
    load_checkpoint,
    remove_stale_temporaries,
    save_checkpoint,
    to_jsonable,
    truncate_jsonl,
    write_json,
)
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import Task, Validator

METRICS_LOG = "metrics.jsonl"


def _rng_state(generator: torch.Generator) -> dict:
    """Every random state the loop depends on, as tensors, numbers, lists and dicts only (so the
    checkpoint loads with weights_only=True): numpy's MT19937 keys as an int64 tensor, Python's
    state as a list."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": int(version), "state": [int(v) for v in internal],
                   "gauss_next": None if gauss_next is None else float(gauss_next)},
    }


def _set_rng_state(generator: torch.Generator, state: dict) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["generator"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


class Trainer:
    """Runs a Task in a run directory; `fit()` trains until a limit, `resume()` restores state first."""

    def __init__(self, task: Task, loop: Loop, optim: Optim, run_dir: Path, validator: Validator | None = None,
                 extra_state: dict | None = None, step_lock: threading.Lock | None = None,
                 started_at: float | None = None):
        """`validator(step, out_dir)` scores the model (default: the task's `validate`).
        `started_at` (a `time.perf_counter()` value, default now): when this session started, so
        that the wall-clock budget counts its data loading too.
        `step_lock` (any lock: a context manager), when given, is held during each step and its
        validation / checkpoint, so another thread (the live viewer) can render from the task
        between steps without races."""
        self.task = task
        self.step_lock = step_lock
        self.pause: threading.Event | None = None  # while set, the loop waits between steps (the viewer's pause)
        self.held = False  # True while the loop waits on `pause`
        self.config = loop
        self.optim_config = optim
        self.validator = validator if validator is not None else task.validate
        config = loop
        self.run_dir = Path(run_dir)
        self.comm = current_comm()  # data-parallel workers (ngpkit.distributed): rank 0 alone writes and prints
        self._agreed: tuple[bool, float] | None = None  # workers: (limit reached, budget used) agreed at the last step
        if self.comm.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self.extra_state = extra_state or {}
        self.generator = torch.Generator().manual_seed(config.seed)
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)
        groups = task.param_groups()
        for g in groups:
            g.setdefault("weight_decay", 0.0)
            g["base_lr"] = optim.lr * g.pop("lr_scale", 1.0)
            g["lr"] = g["base_lr"]
        # fused=True: one pass over each parameter instead of several (≈7× faster on a 5M-entry
        # hash table on the 2-core CPU); same math and state_dict as the default implementation.
        for g in groups:
            g["params"] = list(g["params"])
        fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for g in groups for p in g["params"])
        self.optimizer = torch.optim.Adam(groups, lr=optim.lr, betas=tuple(optim.betas), eps=optim.eps, fused=fused)
        self.step = 0
        self.train_seconds = 0.0
        self.wall_seconds = 0.0  # the budget's clock: every session's wall time up to its last step
        self._session_start = time.perf_counter() if started_at is None else started_at
        self._clock_start: float | None = None  # perf_counter() at wall_seconds 0 (while fitting)
        self._reserve = self._val_seconds = self._save_seconds = 0.0  # the final validation and save's cost
        self.samples_seen = 0  # field samples (rays x samples, or points) trained on, for samples/s
        self.nonfinite = NonFiniteGuard()  # steps with a NaN / infinite loss or gradient are skipped
        self.history: list[dict] = []  # validation results with step and time
        self._writer = None
        self._purge_step: int | None = None  # TensorBoard: hide events logged after the checkpoint
        self.interrupted_by: str | None = None  # set when fit() stopped for a signal ("Ctrl-C", "SIGTERM")
        self._last_save = 0.0  # training seconds at the last checkpoint
        self._saved_step: int | None = None  # the step the checkpoint on disk holds
        removed = remove_stale_temporaries(self.run_dir) if self.comm.is_main else []  # of a process killed while saving
        if removed:
            names = ", ".join(p.name for p in removed[:3]) + (", ..." if len(removed) > 3 else "")
            print(f"removed {len(removed)} temporary file(s) of an interrupted save from {self.run_dir}: {names}",
                  flush=True)

    # --- state -----------------------------------------------------------------------------
    def checkpoint_state(self) -> dict:
        return {
            "step": self.step,
            "train_seconds": self.train_seconds,
            "wall_seconds": self._wall(),
            "samples_seen": self.samples_seen,
            "task": self.task.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": _rng_state(self.generator),
            "history": json.loads(json.dumps(to_jsonable(self.history))),  # plain numbers (no numpy scalars)
            **self.extra_state,
        }

    def save(self, signals: _Signals | None = None) -> Path:
        """Write the checkpoint atomically; while `signals` is given, Ctrl-C / SIGTERM wait until it is done."""
        path = self.run_dir / CHECKPOINT
        if not self.comm.is_main:
            return path
        t0 = time.perf_counter()
        with signals.deferred() if signals is not None else contextlib.nullcontext():
            save_checkpoint(path, self.checkpoint_state())
        self._save_seconds = time.perf_counter() - t0
        self._last_save, self._saved_step = self.train_seconds, self.step
        return path

    def resume(self) -> None:
        """Restore step, task, optimizer and RNG state from the run's checkpoint, and cut
        metrics.jsonl back to its step (records of steps after it were lost with the process)."""
        state = load_checkpoint(self.run_dir)
        try:
            self.task.load_state_dict(state["task"])
            self.optimizer.load_state_dict(state["optimizer"])
            _set_rng_state(self.generator, state["rng"])
            self.step = int(state["step"])
            self.train_seconds = float(state["train_seconds"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise RunError(f"{self.run_dir / CHECKPOINT}: does not match this run ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:200] if str(exc) else exc!r})") from None
        self.samples_seen = int(state.get("samples_seen", 0))
        self.wall_seconds = float(state.get("wall_seconds", self.train_seconds))
        self.history = list(state.get("history", []))
        dropped = truncate_jsonl(self.run_dir / METRICS_LOG, self.step) if self.comm.is_main else 0
        if dropped:
            print(f"{self.run_dir / METRICS_LOG}: dropped {dropped} record(s) logged after the checkpoint's step "
                  f"{self.step}", flush=True)
        self._purge_step = self.step + 1
        self._saved_step = self.step

    # --- logging ---------------------------------------------------------------------------
    def _log(self, record: dict) -> None:
        if not self.comm.is_main:
            return
        path = self.run_dir / METRICS_LOG
        try:
            with open(path, "a") as f:
                f.write(json.dumps(record) + "\n")
        except OSError as exc:  # a full disk: stop here, the last checkpoint stands
            standing = "no checkpoint yet" if self._saved_step is None else f"the checkpoint of step {self._saved_step} stands"
            raise NgpError(f"{path}: cannot write: {exc.strerror or exc}; training stopped ({standing})") from exc
        if self.config.tensorboard:
            if self._writer is None:
                try:
                    from torch.utils.tensorboard import SummaryWriter

                    self._writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self._purge_step)
                except ImportError:
                    self.config.tensorboard = False
                    return
            prefix = record.get("kind", "train")
            for key, value in record.items():
                if isinstance(value, (int, float)) and key not in ("step", "kind"):
                    self._writer.add_scalar(f"{prefix}/{key}", value, record["step"])

    def validate(self) -> dict[str, float]:
        if not self.comm.is_main:
            return {}
        out_dir = self.run_dir / "val" / f"step_{self.step:06d}"
        t0 = time.perf_counter()
        metrics = self.validator(self.step, out_dir)
        self._val_seconds = time.perf_counter() - t0
        entry = {"kind": "val", "step": self.step, "train_seconds": round(self.train_seconds, 3),
                 "wall_seconds": round(self._wall(), 3), "val_seconds": round(self._val_seconds, 3), **metrics}
        self.history.append(entry)
        self._log(entry)
        return metrics

    # --- loop ------------------------------------------------------------------------------
    def _set_lr(self) -> float:
        factor = self.task.lr_factor(self.step, self.budget_used())
        for g in self.optimizer.param_groups:
            g["lr"] = g["base_lr"] * factor
        return self.optim_config.lr * factor

    def _wall(self) -> float:
        """The budget's clock: wall seconds of every session so far (live while fitting)."""
        if self._clock_start is not None:
            self.wall_seconds = time.perf_counter() - self._clock_start
        return self.wall_seconds

    def budget_used(self) -> float:
        if self._agreed is not None:
            return self._agreed[1]
        cfg = self.config
        done = self.step / max(cfg.steps, 1)
        if cfg.max_minutes:
            done = max(done, self._wall() / (cfg.max_minutes * 60.0))
        return min(done, 1.0)

    def _room_for(self, seconds: float) -> bool:
        """Whether `seconds` of work (a validation round) still fit in the wall-clock budget
        before the final validation and save."""
        cfg = self.config
        return cfg.max_minutes is None or self._wall() + self._reserve + seconds < cfg.max_minutes * 60.0

    def _limit_reached(self) -> bool:
        if self._agreed is not None:
            return self._agreed[0]
        """The step limit, or the wall-clock budget less what the final validation and save will
        take (the last measured ones)."""
        cfg = self.config
        if self.step >= cfg.steps:
            return True
        return cfg.max_minutes is not None and self._wall() + self._reserve >= cfg.max_minutes * 60.0

    def _agree(self, stop: _Signals) -> None:
        """Data-parallel workers: every one takes the same limit, learning-rate schedule and signal
        decisions at the same step (each measures its own clock)."""
        self._agreed = None
        limit, used, stop.agreed = self.comm.agree_stop(self._limit_reached(), self.budget_used(), stop.local)
        self._agreed = (limit, used)

    def _checkpoint_due(self) -> bool:
        cfg = self.config
        if self._limit_reached():
            return False  # the final save follows
        by_steps = cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0
        by_time = cfg.checkpoint_minutes and self.train_seconds - self._last_save >= cfg.checkpoint_minutes * 60.0
        return bool(by_steps or by_time)

    def fit(self) -> dict:
        """Train until the step or time limit; returns the final metrics, or {} when interrupted
        (then `interrupted_by` says by what, and the checkpoint holds the last finished step).

        In the main thread, Ctrl-C (SIGINT) and SIGTERM stop at the next step boundary and save; a
        validation in progress is abandoned (it changes nothing); signals during a save wait until
        it is written; a third signal abandons the step in progress without saving (the last
        checkpoint stands)."""
        cfg = self.config
        progress = TrainProgress(cfg.steps, self.step, cfg.progress and self.comm.is_main, cfg.max_minutes, cfg.log_seconds, self.history)
        last_val_time = self.train_seconds
        self._last_save = self.train_seconds
        self.interrupted_by = None
        stop = _Signals(synced=self.comm.distributed)
        in_step = False
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        if stop.synced:
            self.comm.broadcast_tensors(params, "sharing the initial weights")  # identical on every worker
            self._agree(stop)
        window_rays, window_seconds = 0, 0.0
        with stop, self._writer_closed(), self._budget_clock():
            try:
                while not self._limit_reached() and not stop.requested:
                    paused_at = time.perf_counter()
                    while self.pause is not None and self.pause.is_set() and not stop.requested:
                        self.held = True  # between two steps, waiting for the resume
                        time.sleep(0.05)  # paused: no step, no training time counted; Ctrl-C still stops
                    self.held = False
                    self._clock_start += time.perf_counter() - paused_at  # nor budget time
                    if stop.requested:
                        break
                    with self.step_lock or contextlib.nullcontext():
                        in_step = True
                        t0 = time.perf_counter()
                        lr = self._set_lr()
                        self.optimizer.zero_grad(set_to_none=True)
                        out = self.task.train_step(self.step, self.generator)
                        if not out.backward_done:
                            out.loss.backward()
                        if stop.synced:  # the global batch's gradient, and its figures
                            out.rays, loss, out.samples = self.comm.average_gradients(
                                params, out.rays, float(out.loss.detach()), out.samples)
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
                        dt = time.perf_counter() - t0
                        self.train_seconds += dt
                        in_step = False
                        window_rays += out.rays
                        self.samples_seen += out.samples
                        window_seconds += dt
                        if self.step % cfg.log_every == 0 or self.step == 1:
                            rays_per_s = window_rays / max(window_seconds, 1e-9)
                            record = {"kind": "train", "step": self.step,
                                      "train_seconds": round(self.train_seconds, 3),
                                      "loss": float(out.loss.detach()), "lr": lr, "rays_per_s": rays_per_s,
                                      "samples": out.samples, **out.log}
                            if self.nonfinite.skipped:
                                record["skipped_steps"] = self.nonfinite.skipped
                            self._log(record)
                            progress.logged(record, self.budget_used(), self.train_seconds)
                            window_rays, window_seconds = 0, 0.0
                        progress.stepped(self.train_seconds, self.budget_used())
                        if stop.requested:
                            break
                        due_steps = cfg.val_every and self.step % cfg.val_every == 0
                        due_time = cfg.val_minutes and self.train_seconds - last_val_time >= cfg.val_minutes * 60.0
                        if (due_steps or due_time) and not self._limit_reached() and self._room_for(self._val_seconds):
                            with stop.deferred() if stop.synced else stop.abandoning():  # the others wait
                                self.validate()
                            last_val_time = self.train_seconds
                        if self._checkpoint_due():
                            self.save(stop)
                        self._reserve = self._val_seconds + self._save_seconds  # the final ones will cost as much
            except KeyboardInterrupt:
                stop.requested = stop.requested or "Ctrl-C"
            finally:
                progress.close()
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
            summary = {"step": self.step, "train_seconds": self.train_seconds, "wall_seconds": self._wall(),
                       "samples_per_s": self.samples_seen / max(self.train_seconds, 1e-9), **final}
            with stop.deferred():
                if self.comm.is_main:
                    write_json(self.run_dir / "metrics.json", {"final": summary, "history": self.history})
            return summary

    def _stopped(self, stop: _Signals, in_step: bool, saved: bool = False) -> dict:
        """After a signal: save (unless a step was abandoned half done) and say what happened."""
        self.interrupted_by = stop.requested
        checkpoint = self.run_dir / CHECKPOINT
        if in_step:
            standing = "no checkpoint was saved" if self._saved_step is None else \
                f"the checkpoint of step {self._saved_step} stands"
            print(f"{stop.requested}: abandoned step {self.step + 1} without saving ({standing})", flush=True)
            return {}
        if not saved:
            self.save(stop)
        print(f"{stop.requested}: stopped at step {self.step}; checkpoint saved to {checkpoint} "
              f"(continue with: ngp train --resume {self.run_dir})", flush=True)
        return {}

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    @contextlib.contextmanager
    def _budget_clock(self) -> Iterator[None]:
        """The wall clock runs while fit() does, from this session's start on top of earlier
        sessions' time; it stops (`wall_seconds` frozen) however fit() ends."""
        self._clock_start = self._session_start - self.wall_seconds
        try:
            yield
        finally:
            self._wall()
            self._clock_start = None
            self._session_start = time.perf_counter()  # a later fit() of this Trainer starts from there

    @contextlib.contextmanager
    def _writer_closed(self) -> Iterator[None]:
        """The TensorBoard writer is closed however fit() ends."""
        try:
            yield
        finally:
            self._close_writer()


_SIGNAL_NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}
ABORT_AFTER = 3  # the signal that abandons a step in progress (the first two only stop and save)


def _say(text: str) -> None:
    """Write to stderr's file descriptor directly: safe inside a signal handler (print could
    re-enter a buffered stream the interrupted code was writing to)."""
    try:
        os.write(2, (text + "\n").encode())
    except OSError:
        pass


class _Signals:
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

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for signum in _SIGNAL_NAMES:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}
