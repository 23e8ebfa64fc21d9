"""One generic training loop for every task (NeRF, Instant-NGP, image, SDF).

A task owns its model and data and answers a small protocol (`Task`); the loop owns the
optimizer, learning-rate schedule, progress bar, logging, validation cadence, wall-clock and
step limits, checkpoints (atomic), exact resume (same step, optimizer state and RNG) and Ctrl-C.
`max_minutes` counts training time only: validation and checkpointing are excluded, and both
clocks are logged.
"""

from __future__ import annotations

import contextlib
import json
import random
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ngpkit.runio import CHECKPOINT, load_checkpoint, save_checkpoint, write_json


@dataclass
class TrainConfig:
    """Loop settings shared by all tasks (saved in the run's config.json)."""

    steps: int = 20000
    max_minutes: float | None = None
    lr: float = 1e-2
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-15
    val_every: int = 1000  # steps between validations (0: only at the end)
    val_minutes: float | None = None  # also validate every this many training minutes
    checkpoint_every: int = 2000
    log_every: int = 25
    seed: int = 0
    progress: bool = True
    tensorboard: bool = True


@dataclass
class StepOutput:
    loss: torch.Tensor
    log: dict[str, float]  # scalars shown and logged (e.g. psnr)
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

    def validate(self, step: int, out_dir: Path | None) -> dict[str, float]:
        """Metrics on held-out data; writes renders to out_dir when given."""

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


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

    def __init__(self, task: Task, config: TrainConfig, run_dir: Path, extra_state: dict | None = None,
                 step_lock: threading.Lock | None = None):
        """`step_lock` (any lock: a context manager), when given, is held during each step and its
        validation / checkpoint, so another thread (the live viewer) can render from the task
        between steps without races."""
        self.task = task
        self.step_lock = step_lock
        self.config = config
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
            g["base_lr"] = config.lr * g.pop("lr_scale", 1.0)
            g["lr"] = g["base_lr"]
        # fused=True: one pass over each parameter instead of several (≈7× faster on a 5M-entry
        # hash table on the 2-core CPU); same math and state_dict as the default implementation.
        for g in groups:
            g["params"] = list(g["params"])
        fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for g in groups for p in g["params"])
        self.optimizer = torch.optim.Adam(groups, lr=config.lr, betas=config.betas, eps=config.eps, fused=fused)
        self.step = 0
        self.train_seconds = 0.0
        self.history: list[dict] = []  # validation results with step and time
        self._writer = None

    # --- state -----------------------------------------------------------------------------
    def checkpoint_state(self) -> dict:
        return {
            "step": self.step,
            "train_seconds": self.train_seconds,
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
        metrics = self.task.validate(self.step, out_dir)
        entry = {"kind": "val", "step": self.step, "train_seconds": round(self.train_seconds, 3), **metrics}
        self.history.append(entry)
        self._log(entry)
        return metrics

    # --- loop ------------------------------------------------------------------------------
    def _set_lr(self) -> float:
        factor = self.task.lr_factor(self.step, self.budget_used())
        for g in self.optimizer.param_groups:
            g["lr"] = g["base_lr"] * factor
        return self.config.lr * factor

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

    def _eta(self) -> str:
        """Remaining training time from the budget used so far (steps or minutes)."""
        used = self.budget_used()
        if used <= 0.0 or self.train_seconds <= 0.0:
            return "?"
        left = int(self.train_seconds * (1.0 - used) / used)
        return f"{left // 3600}:{left // 60 % 60:02d}:{left % 60:02d}" if left >= 3600 else f"{left // 60}:{left % 60:02d}"

    def fit(self) -> dict:
        """Train until the step or time limit; returns the final metrics (empty after Ctrl-C).

        Ctrl-C (SIGINT, when run in the main thread) stops at the next step boundary, saves a
        checkpoint and returns; a second Ctrl-C aborts at once, saving only when no step was
        half done (the last periodic checkpoint stands otherwise)."""
        cfg = self.config
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            # tqdm's own ETA assumes the step limit; the postfix shows one from the whole budget
            bar = tqdm(total=cfg.steps, initial=self.step, dynamic_ncols=True, desc="train",
                       bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        last_val_time = self.train_seconds
        stop = _StopFlag()
        in_step = False
        window_rays, window_seconds = 0, 0.0
        try:
            with stop:
                while not self._limit_reached() and not stop.requested:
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
                        window_seconds += dt
                        if self.step % cfg.log_every == 0 or self.step == 1:
                            rays_per_s = window_rays / max(window_seconds, 1e-9)
                            record = {"kind": "train", "step": self.step,
                                      "train_seconds": round(self.train_seconds, 3),
                                      "loss": float(out.loss.detach()), "lr": lr, "rays_per_s": rays_per_s,
                                      "samples": out.samples, **out.log}
                            self._log(record)
                            if bar is not None:
                                shown = {"loss": f"{record['loss']:.4f}"}
                                shown.update({k: f"{v:.2f}" for k, v in out.log.items() if k == "psnr"})
                                shown.update({"rays/s": f"{rays_per_s:,.0f}", "eta": self._eta()})
                                bar.set_postfix(shown, refresh=False)
                            window_rays, window_seconds = 0, 0.0
                        if bar is not None:
                            bar.update(1)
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
            if bar is not None:
                bar.close()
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
        summary = {"step": self.step, "train_seconds": self.train_seconds, **final}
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

    def __enter__(self) -> "_StopFlag":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
