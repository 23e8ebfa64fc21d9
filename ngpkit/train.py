"""One generic training loop for every task (NeRF, Instant-NGP, image, SDF).

A task owns its model and data and answers a small protocol (`ngpkit.tasks.protocol.Task`); the
loop owns the optimizer (Adam, from the config's `optim` section), learning-rate schedule,
progress bar, logging, validation cadence, wall-clock and step limits (the `loop` section),
checkpoints (atomic), exact resume (same step, optimizer state and RNG) and Ctrl-C.
`max_minutes` counts training time only: validation and checkpointing are excluded, and both
clocks are logged. Validation is the task's own `validate` unless a validator is given (radiance
fields are scored by `ngpkit.evaluation`).
"""

from __future__ import annotations

import contextlib
import json
import random
import signal
import threading
import time
from pathlib import Path

import numpy as np
import torch

from ngpkit.progress import TrainProgress
from ngpkit.runio import CHECKPOINT, load_checkpoint, save_checkpoint, write_json
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import Task, Validator


def _rng_state(generator: torch.Generator) -> dict:
    return {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_state(generator: torch.Generator, state: dict) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["generator"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class Trainer:
    """Runs a Task in a run directory; `fit()` trains until a limit, `resume()` restores state first."""

    def __init__(self, task: Task, loop: Loop, optim: Optim, run_dir: Path, validator: Validator | None = None,
                 extra_state: dict | None = None, step_lock: threading.Lock | None = None):
        """`validator(step, out_dir)` scores the model (default: the task's `validate`).
        `step_lock` (any lock: a context manager), when given, is held during each step and its
        validation / checkpoint, so another thread (the live viewer) can render from the task
        between steps without races."""
        self.task = task
        self.step_lock = step_lock
        self.pause: threading.Event | None = None  # while set, the loop waits between steps (the viewer's pause)
        self.config = loop
        self.optim_config = optim
        self.validator = validator if validator is not None else task.validate
        config = loop
        self.run_dir = Path(run_dir)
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
        self.samples_seen = 0  # field samples (rays x samples, or points) trained on, for samples/s
        self.history: list[dict] = []  # validation results with step and time
        self._writer = None

    # --- state -----------------------------------------------------------------------------
    def checkpoint_state(self) -> dict:
        return {
            "step": self.step,
            "train_seconds": self.train_seconds,
            "samples_seen": self.samples_seen,
            "task": self.task.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": _rng_state(self.generator),
            "history": self.history,
            **self.extra_state,
        }

    def save(self) -> Path:
        path = self.run_dir / CHECKPOINT
        save_checkpoint(path, self.checkpoint_state())
        return path

    def resume(self) -> None:
        """Restore step, task, optimizer and RNG state from the run's checkpoint."""
        state = load_checkpoint(self.run_dir)
        self.task.load_state_dict(state["task"])
        self.optimizer.load_state_dict(state["optimizer"])
        _set_rng_state(self.generator, state["rng"])
        self.step = int(state["step"])
        self.train_seconds = float(state["train_seconds"])
        self.samples_seen = int(state.get("samples_seen", 0))
        self.history = list(state.get("history", []))

    # --- logging ---------------------------------------------------------------------------
    def _log(self, record: dict) -> None:
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.config.tensorboard:
            if self._writer is None:
                try:
                    from torch.utils.tensorboard import SummaryWriter

                    self._writer = SummaryWriter(str(self.run_dir / "tb"))
                except ImportError:
                    self.config.tensorboard = False
                    return
            prefix = record.get("kind", "train")
            for key, value in record.items():
                if isinstance(value, (int, float)) and key not in ("step", "kind"):
                    self._writer.add_scalar(f"{prefix}/{key}", value, record["step"])

    def validate(self) -> dict[str, float]:
        out_dir = self.run_dir / "val" / f"step_{self.step:06d}"
        metrics = self.validator(self.step, out_dir)
        entry = {"kind": "val", "step": self.step, "train_seconds": round(self.train_seconds, 3), **metrics}
        self.history.append(entry)
        self._log(entry)
        return metrics

    # --- loop ------------------------------------------------------------------------------
    def _set_lr(self) -> float:
        factor = self.task.lr_factor(self.step, self.budget_used())
        for g in self.optimizer.param_groups:
            g["lr"] = g["base_lr"] * factor
        return self.optim_config.lr * factor

    def budget_used(self) -> float:
        cfg = self.config
        done = self.step / max(cfg.steps, 1)
        if cfg.max_minutes:
            done = max(done, self.train_seconds / (cfg.max_minutes * 60.0))
        return min(done, 1.0)

    def _limit_reached(self) -> bool:
        cfg = self.config
        if self.step >= cfg.steps:
            return True
        return cfg.max_minutes is not None and self.train_seconds >= cfg.max_minutes * 60.0

    def fit(self) -> dict:
        """Train until the step or time limit; returns the final metrics (empty after Ctrl-C).

        Ctrl-C (SIGINT, when run in the main thread) stops at the next step boundary, saves a
        checkpoint and returns; a second Ctrl-C aborts at once, saving only when no step was
        half done (the last periodic checkpoint stands otherwise)."""
        cfg = self.config
        progress = TrainProgress(cfg.steps, self.step, cfg.progress, cfg.max_minutes, cfg.log_seconds, self.history)
        last_val_time = self.train_seconds
        stop = _StopFlag()
        in_step = False
        window_rays, window_seconds = 0, 0.0
        try:
            with stop:
                while not self._limit_reached() and not stop.requested:
                    while self.pause is not None and self.pause.is_set() and not stop.requested:
                        time.sleep(0.05)  # paused: no step, no training time counted; Ctrl-C still stops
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
                        self.optimizer.step()
                        self.step += 1
                        self.task.after_step(self.step, self.generator)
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
                            self._log(record)
                            progress.logged(record, self.budget_used(), self.train_seconds)
                            window_rays, window_seconds = 0, 0.0
                        progress.stepped(self.train_seconds, self.budget_used())
                        if stop.requested:
                            break
                        due_steps = cfg.val_every and self.step % cfg.val_every == 0
                        due_time = cfg.val_minutes and self.train_seconds - last_val_time >= cfg.val_minutes * 60.0
                        if (due_steps or due_time) and not self._limit_reached():
                            self.validate()
                            last_val_time = self.train_seconds
                        if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                            self.save()
        except KeyboardInterrupt:
            stop.requested = True
        finally:
            progress.close()
        if stop.requested:
            if in_step:
                print(f"aborted during step {self.step + 1}; not saved (the last periodic checkpoint stands)")
            else:
                self.save()
                print(f"interrupted at step {self.step}; checkpoint saved to {self.run_dir / CHECKPOINT}")
            self._close_writer()
            return {}
        self.save()
        with self.step_lock or contextlib.nullcontext():
            final = self.validate()
        summary = {"step": self.step, "train_seconds": self.train_seconds,
                   "samples_per_s": self.samples_seen / max(self.train_seconds, 1e-9), **final}
        write_json(self.run_dir / "metrics.json", {"final": summary, "history": self.history})
        self._close_writer()
        return summary

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class _StopFlag:
    """While entered (in the main thread), the first SIGINT sets `requested` and the second raises
    KeyboardInterrupt; the previous handler is restored on exit. Elsewhere it does nothing, and a
    KeyboardInterrupt raised by other means still stops the loop."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nCtrl-C: stopping after this step and saving a checkpoint (Ctrl-C again to abort)", flush=True)

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
