"""The Trainer's pause hook (used by the viewer's pause / resume): no steps while paused, training
resumes where it stopped, and Ctrl-C still stops (with a checkpoint) while paused. The test
follows the loop through its `held` event and a step hook, never by sleeping."""

from __future__ import annotations

import os
import signal
import threading

import pytest
from tiny_run import make_tiny_run, trainer

from ngpkit.runs import open_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("pause"))


def test_no_steps_while_paused_then_resumes(run_dir, tmp_path):
    task = open_run(run_dir).task
    loop = trainer(task, tmp_path / "paused", 40)
    loop.pause = threading.Event()
    loop.pause.set()
    train_step = task.train_step
    in_fifth_step = threading.Event()

    def pausing_step(step, generator):  # the viewer's pause pressed during the fifth step
        if step == 4:
            loop.pause.set()
            in_fifth_step.set()  # the loop left its first hold before this step began
        return train_step(step, generator)

    task.train_step = pausing_step
    worker = threading.Thread(target=loop.fit)
    worker.start()
    try:
        assert loop.held.wait(60)
        assert loop.step == 0 and loop.train_seconds == 0.0  # paused before the first step
        loop.pause.clear()
        assert in_fifth_step.wait(60)
        assert loop.held.wait(60)  # held again: after the step in flight when the pause came
        assert loop.step == 5 and loop.pause.is_set()  # stopped between steps
    finally:
        loop.pause.clear()
        worker.join(timeout=120)
    assert not worker.is_alive() and loop.step == 40


def test_ctrl_c_while_paused_saves_and_stops(run_dir, tmp_path):
    loop = trainer(open_run(run_dir).task, tmp_path / "interrupted", 40)
    loop.pause = threading.Event()
    loop.pause.set()

    def interrupt_once_held() -> None:
        if loop.held.wait(60):
            os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=interrupt_once_held)
    sender.start()
    summary = loop.fit()  # in the main thread, so the Trainer's SIGINT handler is installed
    sender.join()
    assert summary == {} and loop.step == 0 and loop.interrupted_by == "Ctrl-C"
    assert (tmp_path / "interrupted" / "checkpoint.pt").is_file()
