"""The Trainer's pause hook (used by the viewer's pause / resume): no steps while paused, training
resumes where it stopped, and Ctrl-C still stops (with a checkpoint) while paused."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
from tiny_run import make_tiny_run, trainer

from ngpkit.runs import open_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("pause"))


def test_no_steps_while_paused_then_resumes(run_dir, tmp_path):
    loop = trainer(open_run(run_dir).task, tmp_path / "paused", 40)
    loop.pause = threading.Event()
    loop.pause.set()
    worker = threading.Thread(target=loop.fit)
    worker.start()
    time.sleep(1.0)
    assert loop.step == 0 and loop.train_seconds == 0.0  # paused before the first step
    loop.pause.clear()
    deadline = time.monotonic() + 60
    while loop.step < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    loop.pause.set()
    time.sleep(0.3)  # the step in flight finishes
    held = loop.step
    time.sleep(1.0)
    assert 5 <= held < 40 and loop.step == held  # stopped between steps
    loop.pause.clear()
    worker.join(timeout=120)
    assert not worker.is_alive() and loop.step == 40


def test_ctrl_c_while_paused_saves_and_stops(run_dir, tmp_path):
    loop = trainer(open_run(run_dir).task, tmp_path / "interrupted", 40)
    loop.pause = threading.Event()
    loop.pause.set()
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    t0 = time.monotonic()
    summary = loop.fit()  # in the main thread, so the Trainer's SIGINT handler is installed
    timer.join()
    assert summary == {} and loop.step == 0 and time.monotonic() - t0 < 30
    assert (tmp_path / "interrupted" / "checkpoint.pt").is_file()
