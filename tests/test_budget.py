"""Honest time budgets: --max-minutes is the run clock (wall seconds of the whole run, validation,
loading and resumed sessions included, the viewer's pause excluded), read by the stop rule, the
validation schedule, the resume check and the progress line; validation under a budget renders a
downscaled copy chosen so one round is a small share of it. Every clock here is a fake one."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from ngpkit.cameras import Cameras
from ngpkit.clock import RunClock, TimeBudget
from ngpkit.commands.train import check_resume_limits
from ngpkit.data.scene import Scene
from ngpkit.errors import NgpError
from ngpkit.evaluation.validator import VAL_BUDGET_FRACTION, ViewValidator, area_downscale
from ngpkit.runio import CHECKPOINT, save_checkpoint
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import StepOutput
from ngpkit.train import Trainer


class FakeClock:
    """A time source that moves only when told to."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class TinyTask:
    """One parameter; each step costs `step_seconds` of the fake clock and each validation
    `val_seconds` (a slow full-resolution render)."""

    def __init__(self, clock: FakeClock, step_seconds: float = 1.0, val_seconds: float = 0.0):
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.clock, self.step_seconds, self.val_seconds = clock, step_seconds, val_seconds
        self.validated_at: list[int] = []

    def param_groups(self):
        return [{"params": [self.w]}]

    def lr_factor(self, step, progress):
        return 1.0

    def train_step(self, step, generator):
        self.clock.now += self.step_seconds
        return StepOutput(loss=(self.w - 1.0).pow(2).sum(), log={}, rays=1, samples=1)

    def after_step(self, step, generator):
        pass

    def state_dict(self):
        return {"w": self.w.detach().clone()}

    def load_state_dict(self, state):
        self.w.data.copy_(state["w"])

    def validate(self, step, out_dir):
        self.validated_at.append(step)
        self.clock.now += self.val_seconds
        return {"psnr": 1.0}


def _loop(**kw) -> Loop:
    return Loop(**{"steps": 10**9, "val_every": 0, "progress": False, "tensorboard": False, "checkpoint_every": 0,
                   "checkpoint_minutes": 0.0, **kw})


def test_the_budget_counts_validation_and_the_run_stops_within_it(tmp_path):
    clock = FakeClock()
    task = TinyTask(clock, step_seconds=1.0, val_seconds=40.0)
    run = Trainer(task, _loop(max_minutes=5.0, val_every=50), Optim(lr=1e-3), tmp_path, clock=clock)
    summary = run.fit()
    # steps 1-50 (t = 50 s), a round (90 s), 51-100 (140 s), a round (180 s); at step 150 (230 s) a
    # round would leave no room for the final one (230 + 40 + 40 > 300): skipped; training stops once
    # the final validation alone fills the rest (260 + 40 >= 300), at step 180, and ends at 300 s
    assert task.validated_at == [50, 100, 180]
    assert summary["step"] == 180 and summary["train_seconds"] == 180.0
    assert summary["wall_seconds"] == 300.0 == clock.now  # the budget, validation included, to the second
    records = [h["wall_seconds"] for h in run.history]
    assert records == [90.0, 180.0, 300.0]


def test_the_budget_counts_the_session_start_and_resumed_sessions(tmp_path):
    clock = FakeClock()
    clock.now = 100.0
    first = Trainer(TinyTask(clock), _loop(max_minutes=1.5), Optim(lr=1e-3), tmp_path, started_at=40.0,
                    clock=clock)  # the session spent its first 60 s loading the data
    assert first.fit()["step"] == 30 and first.wall_seconds == 90.0
    clock.now += 1000.0  # between the sessions: not the run's time
    again = Trainer(TinyTask(clock), _loop(max_minutes=2.5), Optim(lr=1e-3), tmp_path, clock=clock)
    again.resume()
    assert again.wall_seconds == 90.0  # the first session's time is carried over
    summary = again.fit()
    assert summary["step"] == 90 and summary["wall_seconds"] == 150.0  # only what is left of 150 s


def test_the_viewer_s_pause_is_not_counted(tmp_path):
    clock = FakeClock()
    task = TinyTask(clock)
    run = Trainer(task, _loop(steps=10, max_minutes=1.0), Optim(lr=1e-3), tmp_path, clock=clock)
    run.pause = threading.Event()
    run.pause.set()
    worker = threading.Thread(target=run.fit)
    worker.start()
    try:
        assert run.held.wait(60)  # held before its first step
        clock.now += 3600.0  # an hour paused
    finally:
        run.pause.clear()
        worker.join(120)
    assert not worker.is_alive() and run.step == 10 and run.wall_seconds == 10.0


def test_the_run_clock_and_its_budget():
    clock = FakeClock()
    run = RunClock(carried=30.0, source=clock)
    clock.now = 20.0
    with run.paused():
        clock.now = 50.0
    assert run.elapsed() == 50.0  # 30 carried + 20 run, the 30 paused left out
    budget = TimeBudget(1.0, run, reserve=5.0)
    assert budget.fraction() == pytest.approx(50.0 / 60.0) and not budget.spent()
    assert budget.fits(4.0) and not budget.fits(5.0)
    clock.now = 55.0
    assert budget.spent()  # 55 + the 5 s the final validation and save will take
    assert TimeBudget(None, run).fraction() == 0.0 and not TimeBudget(None, run).spent()


def test_resume_is_refused_once_the_run_clock_has_spent_the_budget(tmp_path):
    # 30 s of steps in a run that took 2 minutes (loading, validation): its 1.5-minute budget is
    # spent, whatever the steps alone took
    save_checkpoint(tmp_path / CHECKPOINT, {"step": 10, "train_seconds": 30.0, "wall_seconds": 120.0})
    with pytest.raises(NgpError, match="already ran 2.00 minutes .*the wall clock of the whole run"):
        check_resume_limits(tmp_path, _loop(steps=100, max_minutes=1.5))
    check_resume_limits(tmp_path, _loop(steps=100, max_minutes=2.5))  # room left: no error
    save_checkpoint(tmp_path / CHECKPOINT, {"step": 10, "train_seconds": 100.0})  # before the run clock was kept
    with pytest.raises(NgpError, match="already ran 1.67 minutes"):
        check_resume_limits(tmp_path, _loop(steps=100, max_minutes=1.5))


class SlowRenderer:
    """Rendering costs `per_pixel` seconds of a fake clock per pixel."""

    def __init__(self, clock: FakeClock, per_pixel: float):
        self.clock, self.per_pixel, self.sizes = clock, per_pixel, []

    def render_camera(self, cameras, index, near, far):
        w, h = int(cameras.width[index]), int(cameras.height[index])
        self.clock.now += w * h * self.per_pixel
        self.sizes.append((w, h))
        return {"rgb": np.full((h, w, 3), 0.5, np.float32), "depth": np.zeros((h, w), np.float32),
                "opacity": np.ones((h, w), np.float32)}

    def render_view(self, scene, index):
        return self.render_camera(scene.cameras, index, 0.0, 1.0)


def _scene(width: int, height: int, views: int = 3) -> Scene:
    cams = Cameras.create(np.tile(np.eye(4), (views, 1, 1)), 100.0, 100.0, width / 2, height / 2, width, height)
    images = [np.full((height, width, 3), 128, np.uint8) for _ in range(views)]
    return Scene(format="test", root=Path("scene"), names=[f"v{i}" for i in range(views)], images=images,
                 cameras=cams, splits={"train": np.arange(views), "val": np.arange(views)},
                 aabb=np.array([[-1.0] * 3, [1.0] * 3], np.float32), near=np.full(views, 0.1, np.float32),
                 far=np.full(views, 5.0, np.float32), kind="unbounded")


def test_validation_downscale_is_chosen_from_the_budget_and_logged(capsys):
    clock = FakeClock()
    task = SlowRenderer(clock, per_pixel=1e-5)  # a full round: 3 x 1920x1080 px = 62 s
    check = ViewValidator(task, _scene(1920, 1080), 3, announce=False, budget=TimeBudget(5.0, RunClock(source=clock)))
    before = clock.now
    result = check(100, None)
    # 5 % of 5 minutes is 15 s: 62 s / 4^2 = 3.9 s... 1/2 would be 15.6 s, so 1/4
    assert result["downscale"] == check.factor == 4
    assert "validating at 1/4 resolution" in capsys.readouterr().out
    assert task.sizes[-1] == (480, 270)
    assert clock.now - before <= VAL_BUDGET_FRACTION * 300.0 + 1.0  # the probe plus one round


def test_validation_without_a_budget_is_at_full_resolution(capsys):
    clock = FakeClock()
    task = SlowRenderer(clock, per_pixel=1e-5)
    result = ViewValidator(task, _scene(64, 48), 2, announce=False, budget=TimeBudget(None, RunClock(source=clock)))(1, None)
    assert result["downscale"] == 1 and task.sizes == [(64, 48), (64, 48)]
    assert "resolution" not in capsys.readouterr().out


def test_a_round_over_its_share_halves_the_next_ones_resolution(capsys):
    clock = FakeClock()
    task = SlowRenderer(clock, per_pixel=1e-5)
    check = ViewValidator(task, _scene(256, 256), 1, announce=False, budget=TimeBudget(0.5 / 60, RunClock(source=clock)))
    check.factor = 1  # as if the probe had said full resolution fits
    check(1, None)  # 0.66 s > 5 % of 0.5 s
    assert check.factor == 2 and "validating at 1/2 resolution" in capsys.readouterr().out


def test_area_downscale_is_the_box_mean():
    image = np.arange(5 * 7 * 3, dtype=np.float32).reshape(5, 7, 3)
    small = area_downscale(image, 2)
    assert small.shape == (2, 3, 3)
    np.testing.assert_allclose(small[1, 2], image[2:4, 4:6].mean(axis=(0, 1)))
    assert area_downscale(image, 1) is image


@pytest.mark.parametrize("size", [(100, 60), (504, 378)])  # 504 / 16 = 31.5: whole boxes only
@pytest.mark.parametrize("factor", [2, 4, 16])
def test_a_downscaled_render_matches_the_downscaled_ground_truth(factor, size):
    clock = FakeClock()
    task = SlowRenderer(clock, per_pixel=0.0)
    check = ViewValidator(task, _scene(*size), 1, announce=False)
    check.factor = factor
    assert check(1, None)["downscale"] == factor  # scored without a shape mismatch
    assert task.sizes[-1] == area_downscale(check.scene.image_float(0), factor).shape[1::-1]
