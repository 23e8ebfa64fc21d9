"""Honest time budgets: --max-minutes is wall-clock for the whole run, validation included, and
validation under a budget renders a downscaled copy chosen so one round is a small share of it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ngpkit.cameras import Cameras
from ngpkit.data.scene import Scene
from ngpkit.evaluation.validator import VAL_BUDGET_FRACTION, ViewValidator, area_downscale
from ngpkit.tasks.config import Loop, Optim
from ngpkit.tasks.protocol import StepOutput
from ngpkit.train import Trainer


class TinyTask:
    """One parameter, a quick step; `validate` sleeps like a slow full-resolution render."""

    def __init__(self, val_seconds: float):
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.val_seconds = val_seconds
        self.validations = 0

    def param_groups(self):
        return [{"params": [self.w]}]

    def lr_factor(self, step, progress):
        return 1.0

    def train_step(self, step, generator):
        time.sleep(0.002)
        return StepOutput(loss=(self.w - 1.0).pow(2).sum(), log={}, rays=1, samples=1)

    def after_step(self, step, generator):
        pass

    def state_dict(self):
        return {"w": self.w.detach().clone()}

    def load_state_dict(self, state):
        self.w.data.copy_(state["w"])

    def validate(self, step, out_dir):
        self.validations += 1
        time.sleep(self.val_seconds)
        return {"psnr": 1.0}


def _loop(**kw) -> Loop:
    return Loop(**{"steps": 10**9, "val_every": 0, "progress": False, "tensorboard": False, "checkpoint_every": 0,
                   "checkpoint_minutes": 0.0, **kw})


def test_the_budget_counts_validation_and_the_run_stops_within_it(tmp_path):
    budget = 3.0  # seconds
    task = TinyTask(val_seconds=0.4)
    run = Trainer(task, _loop(max_minutes=budget / 60, val_every=100), Optim(lr=1e-3), tmp_path)
    start = run._session_start = time.perf_counter()  # (building a Trainer can take seconds on a busy machine)
    summary = run.fit()
    wall = time.perf_counter() - start
    assert task.validations >= 3  # validation took a large share of the budget...
    # ... and counted in it: the run, its final validation and save included, ends within the budget
    # (before, it ran 3 s of training plus every validation: 0.4 s each, about 7 s in all)
    assert wall <= budget + 0.3, wall
    assert summary["train_seconds"] < summary["wall_seconds"] <= budget + 0.3
    assert summary["wall_seconds"] - summary["train_seconds"] >= 0.4 * (task.validations - 1)


def test_the_budget_counts_the_session_start_and_resumed_sessions(tmp_path):
    task = TinyTask(val_seconds=0.0)
    first = Trainer(task, _loop(max_minutes=1.5 / 60), Optim(lr=1e-3), tmp_path)
    started = time.perf_counter() - 1.0  # a session that spent a second loading its data
    first._session_start = started
    first.fit()
    assert time.perf_counter() - started <= 1.5 + 0.3
    again = Trainer(TinyTask(0.0), _loop(max_minutes=2.5 / 60), Optim(lr=1e-3), tmp_path)
    again.resume()
    again._session_start = time.perf_counter()  # (constructing a Trainer can take seconds on a busy machine)
    assert again.wall_seconds >= 1.4  # the first session's time is carried over
    start = time.perf_counter()
    again.fit()
    assert time.perf_counter() - start <= 1.0 + 0.3  # only what is left of 2.5 s


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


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
    check = ViewValidator(task, _scene(1920, 1080), 3, announce=False, budget_minutes=5.0, clock=clock)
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
    result = ViewValidator(task, _scene(64, 48), 2, announce=False, clock=clock)(1, None)
    assert result["downscale"] == 1 and task.sizes == [(64, 48), (64, 48)]
    assert "resolution" not in capsys.readouterr().out


def test_a_round_over_its_share_halves_the_next_ones_resolution(capsys):
    clock = FakeClock()
    task = SlowRenderer(clock, per_pixel=1e-5)
    check = ViewValidator(task, _scene(256, 256), 1, announce=False, budget_minutes=0.5 / 60, clock=clock)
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
    check = ViewValidator(task, _scene(*size), 1, announce=False, clock=clock)
    check.factor = factor
    assert check(1, None)["downscale"] == factor  # scored without a shape mismatch
    assert task.sizes[-1] == area_downscale(check.scene.image_float(0), factor).shape[1::-1]
