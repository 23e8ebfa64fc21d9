"""Interruptions inside one process (the Trainer in the main thread, signals sent to ourselves
from inside the step, save or validation they are meant to land in): Ctrl-C and SIGTERM stop at a
step boundary and save; a second signal never loses the save; a signal during a save waits for
it; a third abandons the step; a validation is abandoned at once; checkpoints are also written by
training time (on a fake clock); metrics.jsonl is cut back on resume; stale temporaries go."""

from __future__ import annotations

import dataclasses
import json
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

import ngpkit.train.trainer as trainer_module
from ngpkit.errors import NgpError
from ngpkit.runio import CHECKPOINT, load_checkpoint, remove_stale_temporaries, truncate_jsonl
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import StepOutput
from ngpkit.train import Trainer


def deliver(signum: int = signal.SIGINT, times: int = 1) -> None:
    """Send `signum` to this process `times` times; in the main thread its handler runs before
    the next line, so the signal lands where this is called."""
    for _ in range(times):
        signal.raise_signal(signum)


class SignalTask:
    """One parameter; during the step of index k (as `train_step` gets it) it sends itself the
    signals `signals[k]`, and during each validation `validation_signals` Ctrl-Cs."""

    def __init__(self, signals: dict[int, list[int]] | None = None, validation_signals: int = 0, clock=None):
        self.w = torch.nn.Parameter(torch.zeros(4))
        self.signals, self.validation_signals, self.clock = signals or {}, validation_signals, clock
        self.steps_started = 0
        self.validations_finished = 0

    def param_groups(self):
        return [{"params": [self.w]}]

    def lr_factor(self, step, progress):
        return 1.0

    def train_step(self, step, generator):
        self.steps_started += 1
        if self.clock is not None:
            self.clock.now += 1.0  # a second of a fake clock per step
        for signum in self.signals.get(step, ()):
            deliver(signum)
        return StepOutput(((self.w - torch.rand(4, generator=generator)) ** 2).sum(), {})

    def after_step(self, step, generator):
        pass

    def state_dict(self):
        return {"w": self.w.detach().clone()}

    def load_state_dict(self, state):
        self.w.data.copy_(state["w"])

    def validate(self, step, out_dir):
        deliver(signal.SIGINT, self.validation_signals)
        self.validations_finished += 1
        return {"psnr": np.float64(20.0)}  # a numpy scalar, as validators may give: stored as a plain float


def loop(**changes) -> Loop:
    settings = {"steps": 10**6, "val_every": 0, "checkpoint_every": 0, "checkpoint_minutes": 0.0, "progress": False,
                "tensorboard": False, "log_every": 1, **changes}
    return dataclasses.replace(Loop(), **settings)


@pytest.mark.parametrize("signum, name", [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")])
def test_a_signal_stops_at_a_step_boundary_and_saves(tmp_path, signum, name, capsys):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    task = SignalTask({3: [signum]})  # inside the fourth step
    trainer = Trainer(task, loop(), Optim(), tmp_path)
    summary = trainer.fit()
    assert summary == {} and trainer.interrupted_by == name
    state = load_checkpoint(tmp_path)
    assert state["step"] == trainer.step == task.steps_started == 4  # that step finished, no other began
    assert torch.equal(state["task"]["w"], task.w.detach())
    assert f"{name}: stopped at step 4; checkpoint saved" in capsys.readouterr().out
    assert {s: signal.getsignal(s) for s in before} == before  # the previous handlers are back


def test_a_second_ctrl_c_shortly_after_the_first_still_saves(tmp_path):
    task = SignalTask({1: [signal.SIGINT, signal.SIGINT]})  # both inside the second step
    trainer = Trainer(task, loop(), Optim(), tmp_path)
    summary = trainer.fit()
    assert summary == {} and trainer.interrupted_by == "Ctrl-C"
    assert load_checkpoint(tmp_path)["step"] == trainer.step == task.steps_started == 2  # the step finished, then saved


def test_signals_during_a_save_wait_until_it_is_written(tmp_path, monkeypatch):
    real_save = trainer_module.save_checkpoint

    def interrupted_save(path, state):
        deliver(signal.SIGINT, 3)  # three signals arrive while this save runs
        real_save(path, state)

    monkeypatch.setattr(trainer_module, "save_checkpoint", interrupted_save)
    task = SignalTask()
    trainer = Trainer(task, loop(steps=5), Optim(), tmp_path)  # the final save is the one interrupted
    summary = trainer.fit()
    assert summary == {} and trainer.interrupted_by == "Ctrl-C"  # interrupted: no final validation
    state = load_checkpoint(tmp_path)
    assert state["step"] == 5 and torch.equal(state["task"]["w"], task.w.detach())
    assert not (tmp_path / "metrics.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_third_signal_abandons_the_step_without_saving(tmp_path, capsys):
    trainer = Trainer(SignalTask({5: [signal.SIGINT]}), loop(checkpoint_every=4), Optim(), tmp_path)
    trainer.fit()  # a first run saves at step 4 and at its stop, step 6
    saved = load_checkpoint(tmp_path)["step"]
    assert saved == 6
    task = SignalTask({saved: [signal.SIGINT] * 3})  # all inside the resumed run's first step
    resumed = Trainer(task, loop(checkpoint_every=0), Optim(), tmp_path)
    resumed.resume()
    summary = resumed.fit()
    assert summary == {} and resumed.step == saved and task.steps_started == 1  # the step never finished
    assert load_checkpoint(tmp_path)["step"] == saved
    assert f"abandoned step {saved + 1} without saving (the checkpoint of step {saved} stands)" in capsys.readouterr().out


def test_ctrl_c_abandons_a_validation_at_once_and_saves(tmp_path):
    task = SignalTask(validation_signals=1)
    trainer = Trainer(task, loop(val_every=3), Optim(), tmp_path)
    summary = trainer.fit()
    assert summary == {} and task.validations_finished == 0  # the first validation did not run to its end
    assert load_checkpoint(tmp_path)["step"] == trainer.step == 3


def test_checkpoints_follow_training_time_as_well_as_steps(tmp_path, monkeypatch):
    class FakeClock:
        now = 0.0

        def __call__(self) -> float:
            return self.now

    saved_at = []
    real_save = trainer_module.save_checkpoint
    monkeypatch.setattr(trainer_module, "save_checkpoint", lambda p, s: (saved_at.append(s["train_seconds"]),
                                                                        real_save(p, s)))
    clock = FakeClock()
    trainer = Trainer(SignalTask(clock=clock), loop(steps=100, checkpoint_minutes=0.5), Optim(), tmp_path, clock=clock)
    trainer.fit()
    assert saved_at == [30.0, 60.0, 90.0, 100.0]  # every 30 s of training (a second a step), then the final save


def test_resume_cuts_metrics_back_to_the_checkpoint_and_removes_stale_temporaries(tmp_path, capsys):
    task = SignalTask()
    Trainer(task, loop(steps=6), Optim(), tmp_path).fit()
    log = tmp_path / "metrics.jsonl"
    with open(log, "a") as f:  # steps logged after the checkpoint by a process that was then killed
        for step in (7, 8):
            f.write(json.dumps({"kind": "train", "step": step, "loss": 0.0}) + "\n")
        f.write('{"kind": "train", "st')  # and a line cut short by the kill
    stale = tmp_path / ".checkpoint.pt.k3j2x9.tmp"
    stale.write_bytes(b"\0" * 1000)  # a save killed half way
    resumed = Trainer(SignalTask(), loop(steps=9), Optim(), tmp_path)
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
    task = SignalTask()
    Trainer(task, loop(steps=2), Optim(), tmp_path).fit()
    before = (tmp_path / CHECKPOINT).read_bytes()

    def exploding_save(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", exploding_save)
    resumed = Trainer(SignalTask(), loop(steps=4), Optim(), tmp_path)
    resumed.resume()
    with pytest.raises(NgpError, match=f"{CHECKPOINT}: cannot write: No space left on device"):
        resumed.fit()
    assert (tmp_path / CHECKPOINT).read_bytes() == before
    assert not [p.name for p in Path(tmp_path).iterdir() if p.name.endswith(".tmp")]
