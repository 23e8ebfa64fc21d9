"""Instant-NGP end to end on a tiny synthetic scene: training improves the held-out views, the
training step's renders agree with inference rendering, resume is exact, precision resolves."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_run import build_task, trainer, validator

from ngpkit.cameras import generate_rays
from ngpkit.cli import main as ngp
from ngpkit.data.background import render_color
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.metrics import psnr
from ngpkit.ops.mlp import bf16_uses_amx
from ngpkit.render.packed import render_packed, sample_points
from ngpkit.runio import load_checkpoint

TINY_FIELD = {"n_levels": 8, "log2_T": 14, "model.n_max": 256, "target_samples": 1 << 13, "val_views": 2}
TINY = {**TINY_FIELD, "sampler": "grid", "sampler.resolution": 32, "sampler.warmup": 32, "sampler.update_every": 8}
TINY_SET = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("ngp") / "scene", res=32, views=16)


def _task(scene_dir: Path, **overrides):
    """A tiny task on the object scene: the occupancy grid's small settings, or with `sampler`
    given, that strategy's own."""
    return build_task("ngp", scene_dir, **{**(TINY_FIELD if "sampler" in overrides else TINY), **overrides})[0]


def test_training_beats_a_constant_colour_on_held_out_views(scene_dir, tmp_path):
    task = _task(scene_dir)
    check = validator(task)
    before = check(0, None)["psnr"]
    trainer(task, tmp_path / "run", 200, log_every=10).fit()
    after = check(200, None)["psnr"]
    scene = task.scene
    constant = np.mean([psnr(np.full(scene.image_float(i).shape, scene.image_float(i).mean((0, 1)), np.float32),
                             scene.image_float(i)) for i in check.views.indices])
    assert after > before + 5.0 and after > constant + 3.0, (before, after, constant)
    # the occupancy grid has learnt where the objects are: most cells are empty
    assert float(task.sampling.grid.occupancy.float().mean()) < 0.5


def test_proposal_sampling_learns_the_scene_with_fixed_samples_per_ray(scene_dir, tmp_path):
    """With sampler:proposal the proposal networks place 8 samples per ray; training still beats
    the untrained field by far, and rendering gives every ray exactly those samples. fp32 on every
    CPU: `precision auto` would train bf16 where AMX is and fp32 elsewhere, two other models."""
    task = _task(scene_dir, sampler="proposal", precision="fp32",
                 **{"sampler.samples": (16, 8), "sampler.field_samples": 8})
    check = validator(task)
    before = check(0, None)["psnr"]
    trainer(task, tmp_path / "run", 200, log_every=10).fit()
    after = check(200, None)["psnr"]
    assert after > before + 5.0, (before, after)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in records if "samples_per_ray" in r][-1]
    assert last["samples_per_ray"] == 8 and last["marched_per_ray"] == 24 and "occupied" not in last
    batch = task.pixel_sampler.sample(64, torch.Generator().manual_seed(3))
    with torch.no_grad():
        rays = task.rays.march(batch.origins, batch.directions, batch.near)
        o, d = rays.origins, rays.dirs
        samples = task.sampling.proposed(rays).samples
    assert samples.packed_info[:, 1].eq(8).all()
    # inference renders those samples densely (ProposalSampling.render): the pixels of the packed renderer
    with torch.no_grad():
        out = task.render_rays(batch.origins, batch.directions, batch.near, None)
        background = torch.tensor(render_color(task.scene.background))
        ref = render_packed(task._field_fn, o, d, samples, background=background)
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out.opacity, ref.opacity, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out.depth, ref.depth, rtol=1e-4, atol=1e-5)
    # whole images share the first network's histograms over cells of sampler.render.stride pixels:
    # a pixel on the cell lattice keeps its own (the same pixel exactly), the others the maximum of their
    # cell's corners (close, not equal); stride 1 is the per-pixel render
    def renders_by_stride(view: int) -> dict[int, np.ndarray]:
        renders = {}
        for stride in (1, 3, 64):
            task.config.sampler.render.stride = stride
            renders[stride] = task.render_view(task.scene, view)["rgb"]
        return renders

    views = [int(v) for v in task.scene.train_indices()[:3]]
    view = views[0]
    images = renders_by_stride(view)
    per_pixel = [task.render_rays(*_pixel_ray(task, view, x, y), None).rgb for x, y in ((0, 0), (5, 7))]
    torch.testing.assert_close(torch.as_tensor(images[1][0, 0]), per_pixel[0][0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(torch.as_tensor(images[1][7, 5]), per_pixel[1][0], rtol=1e-4, atol=1e-5)
    lattice = images[3][::3, ::3]
    np.testing.assert_allclose(lattice, images[1][::3, ::3], rtol=1e-4, atol=1e-5)
    assert not np.allclose(images[3], images[1], atol=1e-5)
    # close, against the per-pixel render, over three views: one view's figure moves by dBs with the
    # training's rounding (this training under torch 2.16: 26.95 / 28.02 / 29.25 dB for stride 3 and
    # 21.10 / 19.74 / 21.19 for stride 64, which shares only the image's corners; an earlier install
    # read 29.25 and 22.30 on the first view), their mean and the gap between the strides less so
    by_view = [images] + [renders_by_stride(other) for other in views[1:]]
    close = {stride: [psnr(renders[stride], renders[1]) for renders in by_view] for stride in (3, 64)}
    assert np.mean(close[3]) > 26.0 and np.mean(close[3]) > np.mean(close[64]) + 5.0, close
    # a stride beyond the image: the lattice is the last row and column too, so the four corners are their own
    corners = (slice(None, None, 31), slice(None, None, 31))
    np.testing.assert_allclose(images[64][corners], images[1][corners], rtol=1e-4, atol=1e-5)
    # nothing of one image's sharing is kept on the task: two threads rendering two views at once
    # (the viewer and validation do) get the pixels of one after the other
    task.config.sampler.render.stride, task.chunk = 3, 64  # 16 chunks an image: room to interleave
    views = [int(v) for v in task.scene.train_indices()[:2]]
    alone = [task.render_view(task.scene, v)["rgb"] for v in views]
    together: dict[int, list] = {v: [] for v in views}

    def render_repeatedly(v: int) -> None:
        for _ in range(4):
            together[v].append(task.render_view(task.scene, v)["rgb"])

    threads = [threading.Thread(target=render_repeatedly, args=(v,)) for v in views]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for v, expected in zip(views, alone):
        assert len(together[v]) == 4
        for image in together[v]:
            np.testing.assert_allclose(image, expected, rtol=1e-4, atol=1e-5)


def _pixel_ray(task, view: int, x: int, y: int):
    """The ray (origin, unit direction, near) through the centre of pixel (x, y) of a view."""
    o, d = generate_rays(task.scene.cameras, view, torch.tensor([x + 0.5]), torch.tensor([y + 0.5]), normalize=True)
    return o, d, torch.tensor([float(task.scene.near[view])])


def test_inference_rendering_matches_the_training_render(scene_dir, tmp_path):
    """render_rounds (rounds, early termination) gives the colours of one full differentiable pass."""
    task = _task(scene_dir, random_background=False, **{"sampler.render.alpha_threshold": 0.0})
    trainer(task, tmp_path / "run", 60).fit()
    batch = task.pixel_sampler.sample(256, torch.Generator().manual_seed(3))
    bg = torch.ones(3)  # the synthetic scene's white background
    with torch.no_grad():
        o, d, t_near, t_far, _ = task.rays.march(batch.origins, batch.directions, batch.near)
        samples = task.sampling.march(o, d, None, t_near=t_near, t_far=t_far).samples
        full = render_packed(task._field_fn, o, d, samples, background=bg)
        rounds = task.render_rays(batch.origins, batch.directions, batch.near, batch.far)
    full_rgb = full.rgb
    # early termination drops at most T < 1e-4 of the weight per ray
    torch.testing.assert_close(rounds.rgb, full_rgb, atol=2e-3, rtol=0)
    torch.testing.assert_close(rounds.opacity, full.opacity, atol=2e-3, rtol=0)


def test_compaction_clamps_its_alpha_threshold_to_the_mean_alpha(scene_dir, tmp_path):
    """While every density is small (a fresh field: alpha about 2e-3), compaction keeps the samples
    above the mean alpha instead of dropping all of them; inference then uses the threshold the
    last step used, and a checkpoint keeps it."""
    task = _task(scene_dir)
    warmup = task.config.sampler.warmup
    batch = task.pixel_sampler.sample(256, torch.Generator().manual_seed(5))
    rays = task.rays.march(batch.origins, batch.directions)
    o, d, t_near, t_far, _ = rays
    samples = task.sampling.march(o, d, None, t_near=t_near, t_far=t_far).samples
    with torch.no_grad():
        sigma = task.field.density(sample_points(o, d, samples)[0]).float().reshape(-1)
    alpha = -torch.expm1(-sigma * samples.deltas)
    assert float(alpha.max()) < 1e-2  # a fixed threshold would keep nothing

    def visible(step):
        drawn = task.sampling._march_visible(step, rays, None)
        return drawn.samples, drawn.marched

    kept, marched = visible(warmup - 1)
    assert task.sampling.trained_alpha_threshold == 0.0 and kept.n_samples == marched  # nothing opaque yet: all kept
    assert abs(marched - samples.n_samples) <= samples.n_samples // 1000  # the lattice's rounding where rays resume
    kept, _ = visible(warmup)
    assert task.sampling.trained_alpha_threshold == pytest.approx(float(alpha.double().mean()), rel=1e-5)
    assert 0 < kept.n_samples < samples.n_samples
    assert task.sampling.render_alpha_threshold == task.sampling.trained_alpha_threshold
    other = _task(scene_dir)
    other.load_state_dict(task.state_dict())
    assert other.sampling.render_alpha_threshold == task.sampling.trained_alpha_threshold
    assert _task(scene_dir, **{"sampler.render.alpha_threshold": 0.0}).sampling.render_alpha_threshold == 0.0


@pytest.mark.parametrize("sampler,table_precision", [("occupancy", "fp32"), ("proposal", "fp32"), ("occupancy", "fp16")])
def test_resume_is_exact(scene_dir, tmp_path, sampler, table_precision):
    """fp16: the tables read rounded to half are remade from the resumed float32 tables, as in training."""
    sets = TINY_SET if sampler == "occupancy" else [f"--set={k}={json.dumps(v)}" for k, v in
                                                    {**TINY_FIELD, "sampler": "proposal"}.items()]
    sets = [*sets, f"--set=model.table_precision={table_precision}"]
    common = ["--method", "ngp", *sets, "--no-progress", "--val-every", "0"]
    assert ngp(["train", str(scene_dir), *common, "--steps", "40", "--out", str(tmp_path / "a")]) == 0
    assert ngp(["train", str(scene_dir), *common, "--steps", "20", "--out", str(tmp_path / "b")]) == 0
    assert ngp(["train", "--resume", str(tmp_path / "b"), "--steps", "40", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert a["step"] == b["step"] == 40
    for key, value in a["task"]["field"].items():
        assert torch.equal(value, b["task"]["field"][key]), key
    assert ("grid" in a["task"]) == (sampler == "occupancy") and ("proposal" in a["task"]) == (sampler == "proposal")
    for key, value in a["task"].get("grid", {}).items():
        assert torch.equal(value, b["task"]["grid"][key]), key
    for key, value in a["task"].get("proposal", {}).items():
        assert torch.equal(value, b["task"]["proposal"][key]), key
    assert a["task"]["n_rays"] == b["task"]["n_rays"]


def test_precision_auto_is_bf16_only_with_amx(scene_dir):
    task = _task(scene_dir)
    expected = "bf16" if bf16_uses_amx() else "fp32"
    assert task.field.density_mlp.precision == task.field.color_mlp.precision == expected
    assert _task(scene_dir, precision="fp32").field.color_mlp.precision == "fp32"
    with pytest.raises(NgpError, match="model.precision: expected one of auto, fp32, bf16"):
        _task(scene_dir, precision="fp16")


def test_learning_rate_decays_over_a_time_budget_only(scene_dir):
    """The paper's step decay always; under --max-minutes also the exponential budget decay
    from budget_decay_start to budget_decay_final (the step schedule cannot see a time budget's end)."""
    steps_only = _task(scene_dir)
    assert steps_only.lr_factor(100, 0.9) == 1.0  # a step budget: the paper's schedule alone
    assert steps_only.lr_factor(20000, 0.9) == pytest.approx(0.33)
    timed = _task(scene_dir, max_minutes=10.0)
    optim = timed.config.optim
    assert timed.lr_factor(100, optim.budget_decay_start) == 1.0
    assert timed.lr_factor(100, 1.0) == pytest.approx(optim.budget_decay_final)
    halfway = (1.0 + optim.budget_decay_start) / 2
    assert timed.lr_factor(100, halfway) == pytest.approx(optim.budget_decay_final ** 0.5)
    assert timed.lr_factor(20000, 1.0) == pytest.approx(0.33 * optim.budget_decay_final)
