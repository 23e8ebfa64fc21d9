"""Interruptions inside one process (the Trainer in the main thread, signals sent to ourselves):
Ctrl-C and SIGTERM stop at a step boundary and save; a second signal never loses the save; a
signal during a save waits for it; a third abandons the step; a validation is abandoned at once;
checkpoints are also written by training time; metrics.jsonl is cut back on resume; stale
temporaries go."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import ngpkit.train as train_module
from ngpkit.errors import NgpError
from ngpkit.runio import CHECKPOINT, load_checkpoint, remove_stale_temporaries, truncate_jsonl
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import StepOutput
from ngpkit.train import Trainer


class SlowTask:
    """One parameter; each step (and validation) sleeps, so that signals land inside them."""

    def __init__(self, step_seconds: float = 0.0, val_seconds: float = 0.0):
        self.w = torch.nn.Parameter(torch.zeros(4))
        self.step_seconds, self.val_seconds = step_seconds, val_seconds
        self.steps_started = 0
        self.validations_finished = 0

    def param_groups(self):
        return [{"params": [self.w]}]

    def lr_factor(self, step, progress):
        return 1.0

    def train_step(self, step, generator):
        self.steps_started += 1
        time.sleep(self.step_seconds)
        return StepOutput(((self.w - torch.rand(4, generator=generator)) ** 2).sum(), {})

    def after_step(self, step, generator):
        pass

    def state_dict(self):
        return {"w": self.w.detach().clone()}

    def load_state_dict(self, state):
        self.w.data.copy_(state["w"])

    def validate(self, step, out_dir):
        time.sleep(self.val_seconds)
        self.validations_finished += 1
        return {"psnr": np.float64(20.0)}  # a numpy scalar, as validators may give: stored as a plain float


def loop(**changes) -> Loop:
    settings = {"steps": 10**6, "val_every": 0, "checkpoint_every": 0, "checkpoint_minutes": 0.0, "progress": False,
                "tensorboard": False, "log_every": 1, **changes}
    return dataclasses.replace(Loop(), **settings)


def send(*delays: float, signum: int = signal.SIGINT) -> list[threading.Timer]:
    """Send `signum` to this process after each delay (seconds from now)."""
    timers = [threading.Timer(d, os.kill, (os.getpid(), signum)) for d in delays]
    for t in timers:
        t.start()
    return timers


def finish(timers) -> None:
    for t in timers:
        t.join()


@pytest.mark.parametrize("signum, name", [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")])
def test_a_signal_stops_at_a_step_boundary_and_saves(tmp_path, signum, name, capsys):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    task = SlowTask(step_seconds=0.05)
    trainer = Trainer(task, loop(), Optim(), tmp_path)
    timers = send(0.5, signum=signum)
    summary = trainer.fit()
    finish(timers)
    assert summary == {} and trainer.interrupted_by == name
    state = load_checkpoint(tmp_path)
    assert state["step"] == trainer.step > 0 and task.steps_started == trainer.step
    assert torch.equal(state["task"]["w"], task.w.detach())
    assert f"{name}: stopped at step {trainer.step}; checkpoint saved" in capsys.readouterr().out
    assert {s: signal.getsignal(s) for s in before} == before  # the previous handlers are back


def test_a_second_ctrl_c_shortly_after_the_first_still_saves(tmp_path):
    task = SlowTask(step_seconds=1.0)
    trainer = Trainer(task, loop(), Optim(), tmp_path)
    timers = send(1.3, 1.6)  # both inside the second step (1 s to 2 s)
    summary = trainer.fit()
    finish(timers)
    assert summary == {} and trainer.interrupted_by == "Ctrl-C"
    assert load_checkpoint(tmp_path)["step"] == trainer.step == task.steps_started  # the step finished, then saved


def test_signals_during_a_save_wait_until_it_is_written(tmp_path, monkeypatch):
    real_save = train_module.save_checkpoint
    in_save = threading.Event()

    def slow_save(path, state):
        in_save.set()
        time.sleep(1.0)  # three signals arrive while this save runs
        real_save(path, state)

    monkeypatch.setattr(train_module, "save_checkpoint", slow_save)
    task = SlowTask(step_seconds=0.01)
    trainer = Trainer(task, loop(steps=5), Optim(), tmp_path)  # the final save is the one interrupted
    def interrupt_the_save():
        in_save.wait(30)
        for _ in range(3):
            time.sleep(0.2)
            os.kill(os.getpid(), signal.SIGINT)

    timer = threading.Thread(target=interrupt_the_save)
    timer.start()
    summary = trainer.fit()
    timer.join()
    assert summary == {} and trainer.interrupted_by == "Ctrl-C"  # interrupted: no final validation
    state = load_checkpoint(tmp_path)
    assert state["step"] == 5 and torch.equal(state["task"]["w"], task.w.detach())
    assert not (tmp_path / "metrics.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_third_signal_abandons_the_step_without_saving(tmp_path, capsys):
    task = SlowTask(step_seconds=0.05)
    trainer = Trainer(task, loop(checkpoint_every=4), Optim(), tmp_path)
    timers = send(0.8)
    trainer.fit()  # a first run saves at steps 4, 8, ... and at its stop
    finish(timers)
    saved = load_checkpoint(tmp_path)["step"]
    task.step_seconds = 3.0
    resumed = Trainer(task, loop(checkpoint_every=0), Optim(), tmp_path)
    resumed.resume()
    timers = send(0.5, 0.8, 1.1)  # all inside the first (slow) step
    summary = resumed.fit()
    finish(timers)
    assert summary == {} and resumed.step == saved  # the step never finished
    assert load_checkpoint(tmp_path)["step"] == saved
    assert f"abandoned step {saved + 1} without saving (the checkpoint of step {saved} stands)" in capsys.readouterr().out


def test_ctrl_c_abandons_a_validation_at_once_and_saves(tmp_path):
    task = SlowTask(step_seconds=0.01, val_seconds=30.0)
    trainer = Trainer(task, loop(val_every=3), Optim(), tmp_path)
    timers = send(2.0)
    t0 = time.monotonic()
    summary = trainer.fit()
    finish(timers)
    assert summary == {} and time.monotonic() - t0 < 15.0 and task.validations_finished == 0
    assert load_checkpoint(tmp_path)["step"] == trainer.step == 3


def test_checkpoints_follow_training_time_as_well_as_steps(tmp_path, monkeypatch):
    saved_at = []
    real_save = train_module.save_checkpoint
    monkeypatch.setattr(train_module, "save_checkpoint", lambda p, s: (saved_at.append(s["train_seconds"]),
                                                                      real_save(p, s)))
    task = SlowTask(step_seconds=0.05)
    trainer = Trainer(task, loop(steps=40, checkpoint_minutes=0.5 / 60), Optim(), tmp_path)
    trainer.fit()
    periodic = saved_at[:-1]  # the last one is the final save
    assert len(periodic) >= 2
    gaps = [b - a for a, b in zip([0.0, *periodic], periodic)]
    assert all(0.5 <= g < 0.5 + 0.3 for g in gaps), gaps  # due after 0.5 s, written at the next step boundary


def test_resume_cuts_metrics_back_to_the_checkpoint_and_removes_stale_temporaries(tmp_path, capsys):
    task = SlowTask()
    Trainer(task, loop(steps=6), Optim(), tmp_path).fit()
    log = tmp_path / "metrics.jsonl"
    with open(log, "a") as f:  # steps logged after the checkpoint by a process that was then killed
        for step in (7, 8):
            f.write(json.dumps({"kind": "train", "step": step, "loss": 0.0}) + "\n")
        f.write('{"kind": "train", "st')  # and a line cut short by the kill
    stale = tmp_path / ".checkpoint.pt.k3j2x9.tmp"
    stale.write_bytes(b"\0" * 1000)  # a save killed half way
    resumed = Trainer(SlowTask(), loop(steps=9), Optim(), tmp_path)
    assert not stale.exists()
    resumed.resume()
    out = capsys.readouterr().out
    assert ".checkpoint.pt.k3j2x9.tmp" in out and "dropped 3 record(s)" in out
    resumed.fit()
    steps = [json.loads(line)["step"] for line in log.read_text().splitlines()
             if json.loads(line)["kind"] == "train"]
    assert steps == list(range(1, 10))


def test_truncate_jsonl_and_stale_temporaries_units(tmp_path):
    log = tmp_path / "m.jsonl"
    assert truncate_jsonl(log, 3) == 0 and not log.exists()
    log.write_text("".join(json.dumps({"step": s}) + "\n" for s in (1, 2, 3, 4)) + '{"step": 5\n')
    assert truncate_jsonl(log, 3) == 2
    assert [json.loads(x)["step"] for x in log.read_text().splitlines()] == [1, 2, 3]
    assert truncate_jsonl(log, 3) == 0
    keep = [tmp_path / "checkpoint.pt", tmp_path / ".hidden", tmp_path / "notes.tmp"]
    gone = [tmp_path / ".checkpoint.pt.abc.tmp", tmp_path / ".metrics.json.x1.tmp"]
    for p in keep + gone:
        p.write_text("x")
    (tmp_path / ".dir.abc.tmp").mkdir()  # folders are not ours to remove
    assert sorted(remove_stale_temporaries(tmp_path)) == sorted(gone)
    assert all(p.exists() for p in keep) and (tmp_path / ".dir.abc.tmp").is_dir()


def test_checkpoint_file_is_never_half_written_when_the_save_fails(tmp_path, monkeypatch):
    task = SlowTask()
    Trainer(task, loop(steps=2), Optim(), tmp_path).fit()
    before = (tmp_path / CHECKPOINT).read_bytes()

    def exploding_save(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", exploding_save)
    resumed = Trainer(SlowTask(), loop(steps=4), Optim(), tmp_path)
    resumed.resume()
    with pytest.raises(NgpError, match=f"{CHECKPOINT}: cannot write: No space left on device"):
        resumed.fit()
    assert (tmp_path / CHECKPOINT).read_bytes() == before
    assert not [p.name for p in Path(tmp_path).iterdir() if p.name.endswith(".tmp")]
