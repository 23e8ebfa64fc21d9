"""Checkpoints hold no code: they are read with torch.load(weights_only=True), a crafted
checkpoint whose unpickling would run code is refused (and its payload never runs, through the
API or any command), and a save refuses anything the load would refuse."""

from __future__ import annotations

import builtins
import dataclasses
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_reliability_signals import SignalTask
from tiny_run import make_tiny_run

from ngpkit.errors import RunError
from ngpkit.runio import CHECKPOINT, check_plain, load_checkpoint, save_checkpoint
from ngpkit.tasks.config import Loop, Optim
from ngpkit.train import Trainer
from ngpkit.train.random_state import RunRandom, rng_state, set_rng_state


class Payload:
    """Unpickling this creates `marker`: what a malicious checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return builtins.open, (str(self.marker), "w")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("ckpt"), steps=6)


def _plant(run: Path, marker: Path) -> None:
    """Replace the run's checkpoint by a crafted one (the real state, plus the payload)."""
    state = torch.load(run / CHECKPOINT, weights_only=True)
    state["task"]["extra"] = Payload(marker)
    torch.save(state, run / CHECKPOINT)


def test_a_crafted_checkpoint_is_refused_and_its_payload_never_runs(run_dir, tmp_path):
    run = tmp_path / "run"
    subprocess.run(["cp", "-r", str(run_dir), str(run)], check=True)
    marker = tmp_path / "payload-ran"
    _plant(run, marker)
    with pytest.raises(RunError, match=r"refusing to load.*\(io\.open\)") as err:
        load_checkpoint(run)
    assert "\n" not in str(err.value) and str(run / CHECKPOINT) in str(err.value)
    assert not marker.exists()
    # every command that opens a run: one line on stderr, exit 2, nothing executed
    for argv in (["eval", str(run), "--no-lpips"], ["render", str(run), "--views", "0"],
                 ["export", "pointcloud", str(run), "--out", str(tmp_path / "p.ply")],
                 ["train", "--resume", str(run), "--steps", "8"]):
        proc = subprocess.run([sys.executable, "-m", "ngpkit.cli", *argv], capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 2, (argv, proc.stdout, proc.stderr)
        errors = [line for line in proc.stderr.splitlines() if line.startswith("ngp: error:")]
        assert len(errors) == 1 and "refusing to load" in errors[0] and "Traceback" not in proc.stderr, argv
        assert not marker.exists(), argv


def test_a_checkpoint_of_numpy_objects_is_refused_with_a_clear_error(tmp_path):
    torch.save({"step": 1, "task": {}, "rng": {"numpy": np.random.get_state()}}, tmp_path / CHECKPOINT)
    with pytest.raises(RunError, match="refusing to load.*older ngpkit"):
        load_checkpoint(tmp_path)


def test_garbage_and_non_dict_checkpoints_are_run_errors(tmp_path):
    (tmp_path / CHECKPOINT).write_bytes(b"not a zip file at all")
    with pytest.raises(RunError, match="refusing to load: not a plain checkpoint") as err:
        load_checkpoint(tmp_path)
    assert str(tmp_path / CHECKPOINT) in str(err.value) and "\n" not in str(err.value)
    (tmp_path / CHECKPOINT).write_bytes(b"PK\x03\x04 a truncated zip")
    with pytest.raises(RunError, match=r"truncated checkpoint \(20 bytes"):
        load_checkpoint(tmp_path)
    torch.save([1, 2, 3], tmp_path / CHECKPOINT)
    with pytest.raises(RunError, match="not an ngpkit checkpoint"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("bad, where", [
    ({"rng": {"numpy": np.zeros(3)}}, "state.rng.numpy"),
    ({"history": [{"psnr": np.float64(1.0)}]}, r"state.history\[0\].psnr"),
    ({"task": {"fn": print}}, "state.task.fn"),
    ({"task": {("a", 1): 2}}, "state.task"),
    ({"config": Loop()}, "state.config"),
])
def test_save_refuses_what_load_would_refuse_naming_the_key(tmp_path, bad, where):
    with pytest.raises(RunError, match=where):
        save_checkpoint(tmp_path / CHECKPOINT, {"step": 0, **bad})
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


def test_rng_state_is_plain_and_restores_every_generator():
    generator = torch.Generator().manual_seed(3)
    np.random.seed(5)
    random.seed(7)
    np.random.standard_normal()  # numpy caches a gaussian: that is part of the state too
    state = rng_state(generator)
    check_plain(state)
    expected = (torch.rand(3), torch.rand(3, generator=generator), np.random.standard_normal(4), random.random())
    set_rng_state(generator, state)
    again = (torch.rand(3), torch.rand(3, generator=generator), np.random.standard_normal(4), random.random())
    assert torch.equal(expected[0], again[0]) and torch.equal(expected[1], again[1])
    assert np.array_equal(expected[2], again[2]) and expected[3] == again[3]


def test_the_run_is_seeded_once_and_the_initial_weights_leave_the_streams_as_seeded():
    """Whatever the task's build draws (its initial weights), training draws the same numbers after
    it: the streams are as seeded when `initial_weights()` ends."""
    def after_a_build(draws: int) -> tuple:
        rng = RunRandom(11)
        with rng.initial_weights():
            weights = torch.rand(draws)
            np.random.standard_normal(draws)
            random.random()
        return weights, torch.rand(3), torch.rand(3, generator=rng.generator), np.random.standard_normal(2), \
            random.random()

    small, large = after_a_build(5), after_a_build(500)
    torch.manual_seed(11)
    assert torch.equal(small[0], torch.rand(5))  # the weights are drawn from the seed itself
    assert torch.equal(small[1], large[1]) and torch.equal(small[2], large[2])
    assert np.array_equal(small[3], large[3]) and small[4] == large[4]
    torch.manual_seed(11)
    assert torch.equal(small[1], torch.rand(3))  # training starts where the seed does


def test_trainer_checkpoints_load_with_weights_only_and_resume_exactly(tmp_path):
    loop = dataclasses.replace(Loop(), steps=6, val_every=1, checkpoint_every=0, checkpoint_minutes=0.0,
                               progress=False, tensorboard=False, log_every=1)
    full = Trainer(SignalTask(), loop, Optim(lr=0.1), tmp_path / "full")
    full.fit()
    half = Trainer(SignalTask(), dataclasses.replace(loop, steps=3), Optim(lr=0.1), tmp_path / "half")
    half.fit()
    state = torch.load(tmp_path / "half" / CHECKPOINT, weights_only=True)  # plain all the way down
    assert state["step"] == 3 and type(state["history"][0]["psnr"]) is float  # validate gave a numpy scalar
    resumed = Trainer(SignalTask(), loop, Optim(lr=0.1), tmp_path / "half")
    resumed.resume()
    resumed.fit()
    assert torch.equal(resumed.task.w, full.task.w)
