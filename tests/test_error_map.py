"""Error-map ray sampling (ngpkit.data.error_map): the cells' pixel ranges, the distribution a
window's map gives, deposits that estimate the views' own error whatever drew the pixels, exact
resume, and Instant-NGP training with it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_pixels import tiny_scene
from tiny_run import build_task, trainer, validator

from ngpkit.cli import main as ngp
from ngpkit.data.error_map import UNIFORM_SHARE, ErrorMapSampler, window_resolution
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.synthetic import generate
from ngpkit.metrics import psnr
from ngpkit.runio import load_checkpoint

SIZES = [(12, 8), (10, 9), (9, 12)]  # (width, height): cells of unequal pixel counts


def sampler(first_window: int = 4) -> ErrorMapSampler:
    return ErrorMapSampler(PixelSampler(tiny_scene(alpha_views=(), sizes=SIZES + [(3, 3)]), "train"),
                           first_window=first_window)


def end_window_with(em: ErrorMapSampler, errors: torch.Tensor) -> None:
    em.errors, em.since = errors.double().clone(), em.window - 1
    em._end_window()


def test_window_resolution_follows_instant_ngps_rule():
    assert window_resolution(128, 16384, 100, 800) == int(3.5 * (128 * 16384 / 100) ** 0.25) == 42
    assert window_resolution(128, 16384, 100, 20) == 20  # at most the smallest view's side
    assert window_resolution(1, 1, 1000, 800) == 1


@pytest.mark.parametrize("size", [1, 7, 10, 13, 64])
def test_every_pixel_belongs_to_the_cell_whose_range_holds_it(size):
    for res in range(1, size + 1):
        cells = torch.arange(res)
        first, last = cells * size // res, (cells + 1) * size // res
        assert int(first[0]) == 0 and int(last[-1]) == size and bool((last > first).all())
        pixel = torch.arange(size)
        cell = ErrorMapSampler._cell_of(res, pixel.double() + 0.5, torch.full((size,), size))
        assert bool(((first[cell] <= pixel) & (pixel < last[cell])).all())


def test_draws_follow_the_maps_distribution_with_a_uniform_floor():
    em = sampler()
    assert em.resolution is None  # uniform until a window ends
    res = 2
    errors = torch.zeros(3, res, res)
    errors[0, 0, 1], errors[2, 1, 0] = 3.0, 1.0  # two cells hold all the error
    end_window_with(em, errors)
    assert em.resolution == res and em.window == int(4 * 1.5)
    pixels = em._cell_pixels(res)
    expected = (1 - UNIFORM_SHARE) * errors.double() / errors.sum() + UNIFORM_SHARE * pixels / pixels.sum()
    n = 200_000
    batch = em.sample(n, torch.Generator().manual_seed(1))
    local = em._local[batch.view]
    cy = ErrorMapSampler._cell_of(res, batch.py.double(), em.pixels.heights[local])
    cx = ErrorMapSampler._cell_of(res, batch.px.double(), em.pixels.widths[local])
    counts = torch.zeros(3, res, res, dtype=torch.float64)
    counts.index_put_((local, cy, cx), torch.ones(n, dtype=torch.float64), accumulate=True)
    assert torch.allclose(counts / n, expected, atol=4 * (expected * (1 - expected) / n).sqrt().max().item())
    # within a cell the pixels are uniform: view 0's error cell (rows 0-3, columns 6-11) has 24 pixels
    inside = (local == 0) & (cy == 0) & (cx == 1)
    per_pixel = torch.zeros(8, 12)
    per_pixel.index_put_((batch.py[inside].long(), batch.px[inside].long()), torch.ones(int(inside.sum())),
                         accumulate=True)
    block = per_pixel[:4, 6:]
    assert float(per_pixel.sum() - block.sum()) == 0.0 and block.min() > 0.8 * block.mean()
    # the colours are those of the drawn pixels (the PixelSampler's own gathering)
    first = em.pixels._batch(local[:5], batch.py[:5].long(), batch.px[:5].long())
    assert torch.equal(first.rgba, batch.rgba[:5])


def test_deposits_estimate_each_views_error_whatever_drew_the_pixels():
    """The loss of view v is v + 1 everywhere; drawn by a skewed map at one cell per view, the
    deposits per view are proportional to (v + 1) times its pixel count, as under uniform draws."""
    em = sampler(first_window=10**9)
    end_window_with(em, torch.tensor([[[10.0]], [[1.0]], [[0.0]]]))  # view 0 drawn about 10x as often as view 1
    em.window, em.errors = 10**9, torch.zeros(3, 1, 1, dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    drawn = torch.zeros(3)
    for _ in range(40):
        batch = em.sample(5000, g)
        local = em._local[batch.view]
        drawn += torch.bincount(local, minlength=3)
        em.record(batch, (local + 1).float())
    assert drawn[0] > 5 * drawn[1] > 0 and drawn[2] > 0
    pixels = torch.tensor([w * h for w, h in SIZES], dtype=torch.float64)
    truth = torch.arange(1, 4, dtype=torch.float64) * pixels
    estimate = em.errors.reshape(3)
    assert torch.allclose(estimate / estimate.sum(), truth / truth.sum(), rtol=0.05)


def test_a_resumed_sampler_draws_what_an_uninterrupted_one_would():
    def run(em: ErrorMapSampler, g: torch.Generator, steps: int) -> list[torch.Tensor]:
        out = []
        for _ in range(steps):
            batch = em.sample(300, g, jitter=True)
            em.record(batch, batch.rgba[:, 0] * batch.px)  # a loss that varies over the images
            out.append(torch.cat([batch.view[:, None].double(), batch.px[:, None].double(), batch.py[:, None].double()], 1))
        return out

    straight, g = sampler(), torch.Generator().manual_seed(3)
    whole = run(straight, g, 30)
    first, g2 = sampler(), torch.Generator().manual_seed(3)
    head = run(first, g2, 13)
    resumed = sampler()
    resumed.load(first.state())
    tail = run(resumed, g2, 17)
    assert straight.resolution is not None and straight.window > 4 * 1.5  # several windows have ended
    for a, b in zip(whole, head + tail):
        assert torch.equal(a, b)
    assert torch.equal(straight.cdf, resumed.cdf) and torch.equal(straight.errors, resumed.errors)
    assert torch.equal(straight.density, resumed.density)
    assert set(first.state()) == {"window", "since", "errors", "pmf"}  # the drawn map once, as its pmf


def test_a_checkpoint_from_before_the_pmf_still_resumes():
    """States written with the map's cdf and density (and no pmf) draw as the same map does."""
    em, g = sampler(), torch.Generator().manual_seed(5)
    for _ in range(12):
        batch = em.sample(300, g)
        em.record(batch, batch.rgba[:, 0] * batch.px)
    assert em.pmf is not None
    old = {"window": em.window, "since": em.since, "errors": em.errors, "cdf": em.cdf, "density": em.density}
    resumed = sampler()
    resumed.load(old)
    a, b = em.sample(500, torch.Generator().manual_seed(9)), resumed.sample(500, torch.Generator().manual_seed(9))
    assert torch.equal(a.px, b.px) and torch.equal(a.view, b.view)


TINY = {"n_levels": 8, "log2_T": 14, "model.n_max": 256, "target_samples": 1 << 13, "sampler": "grid",
        "sampler.resolution": 32, "sampler.warmup": 32, "sampler.update_every": 8, "rays.error_map": True}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return generate(tmp_path_factory.mktemp("error_map") / "scene", res=32, views=16)


def test_training_with_the_error_map_beats_a_constant_colour(scene_dir, tmp_path):
    task = build_task("ngp", scene_dir, **TINY, **{"rays.error_map_window": 16})[0]
    check = validator(task)
    trainer(task, tmp_path / "run", 200, log_every=10).fit()
    assert task.error_map.resolution is not None and task.error_map.window > 16 * 1.5**2  # three windows ended
    after, scene = check(200, None)["psnr"], task.scene
    constant = np.mean([psnr(np.full(scene.image_float(i).shape, scene.image_float(i).mean((0, 1)), np.float32),
                             scene.image_float(i)) for i in check.views.indices])
    assert after > constant + 3.0, (after, constant)


def test_training_with_the_error_map_resumes_exactly(scene_dir, tmp_path):
    sets = {**TINY, "rays.error_map_window": 8}
    common = ["--method", "ngp", *[f"--set={k}={json.dumps(v)}" for k, v in sets.items()], "--no-progress",
              "--val-every", "0"]
    assert ngp(["train", str(scene_dir), *common, "--steps", "60", "--out", str(tmp_path / "a")]) == 0
    assert ngp(["train", str(scene_dir), *common, "--steps", "25", "--out", str(tmp_path / "b")]) == 0
    assert ngp(["train", "--resume", str(tmp_path / "b"), "--steps", "60", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    maps = a["task"]["error_map"]
    assert maps["window"] > 8 and maps["pmf"] is not None  # windows ended: the map drew the later batches
    for key, value in a["task"]["field"].items():
        assert torch.equal(value, b["task"]["field"][key]), key
    for key in ("pmf", "errors"):
        assert torch.equal(maps[key], b["task"]["error_map"][key]), key
    assert json.loads((tmp_path / "a" / "config.json").read_text())["config"]["rays"]["error_map"] is True
