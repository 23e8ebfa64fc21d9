"""Instant-NGP end to end on a tiny synthetic scene: training improves the held-out views, the
training step's renders agree with inference rendering, resume is exact, precision resolves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ngpkit.cli import main as ngp
from ngpkit.data import load_scene
from ngpkit.data.normalize import apply_normalization
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.ops.mlp import bf16_uses_amx
from ngpkit.runio import load_checkpoint
from ngpkit.tasks import get_method
from ngpkit.tasks.ngp import NgpConfig
from ngpkit.train import TrainConfig, Trainer

TINY = dict(n_levels=8, log2_T=14, n_max=256, target_samples=1 << 13, grid_resolution=32, grid_warmup=32,
            grid_every=8, val_views=2)
TINY_SET = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("ngp") / "scene", res=32, views=16)


def _task(scene_dir: Path, **overrides):
    method = get_method("ngp")
    scene = load_scene(scene_dir)
    scene = apply_normalization(scene, method.normalize(scene))
    torch.manual_seed(0)
    return method.build(scene, NgpConfig(**{**TINY, **overrides}), torch.device("cpu"))


def _train_config(steps: int) -> TrainConfig:
    method = get_method("ngp")
    return TrainConfig(**{**method.train_defaults, "steps": steps, "val_every": 0, "progress": False,
                          "tensorboard": False, "checkpoint_every": 0, "log_every": 10})


def test_training_beats_a_constant_colour_on_held_out_views(scene_dir, tmp_path):
    task = _task(scene_dir)
    before = task.validate(0, None)["psnr"]
    Trainer(task, _train_config(200), tmp_path / "run").fit()
    after = task.validate(200, None)["psnr"]
    scene = task.scene
    constant = np.mean([-10 * np.log10(np.mean((scene.image_float(i, task.background()) -
                                                 scene.image_float(i, task.background()).mean((0, 1))) ** 2))
                        for i in task.val_indices])
    assert after > before + 5.0 and after > constant + 3.0, (before, after, constant)
    # the occupancy grid has learnt where the objects are: most cells are empty
    assert float(task.grid.occupancy.float().mean()) < 0.5


def test_inference_rendering_matches_the_training_render(scene_dir, tmp_path):
    """render_rounds (rounds, early termination) gives the colours of one full differentiable pass."""
    task = _task(scene_dir, random_background=False)
    Trainer(task, _train_config(60), tmp_path / "run").fit()
    batch = task.sampler.sample(256, torch.Generator().manual_seed(3))
    with torch.no_grad():
        samples = task._march(batch.origins, batch.directions, None)
        full = task._shade(batch.origins, batch.directions, samples)
        rounds = task.render_rays(batch.origins, batch.directions, batch.near, batch.far, 0)
    bg = torch.tensor(task.background())
    full_rgb = full.rgb + (1 - full.opacity[:, None]) * bg
    # early termination drops at most T < 1e-4 of the weight per ray
    torch.testing.assert_close(rounds.rgb, full_rgb, atol=2e-3, rtol=0)
    torch.testing.assert_close(rounds.opacity, full.opacity, atol=2e-3, rtol=0)


def test_resume_is_exact(scene_dir, tmp_path):
    common = ["--method", "ngp", *TINY_SET, "--no-progress", "--val-every", "0"]
    assert ngp(["train", str(scene_dir), *common, "--steps", "40", "--out", str(tmp_path / "a")]) == 0
    assert ngp(["train", str(scene_dir), *common, "--steps", "20", "--out", str(tmp_path / "b")]) == 0
    assert ngp(["train", "--resume", str(tmp_path / "b"), "--steps", "40", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert a["step"] == b["step"] == 40
    for key, value in a["task"]["field"].items():
        assert torch.equal(value, b["task"]["field"][key]), key
    for key, value in a["task"]["grid"].items():
        assert torch.equal(value, b["task"]["grid"][key]), key
    assert a["task"]["n_rays"] == b["task"]["n_rays"]


def test_precision_auto_is_bf16_only_with_amx(scene_dir):
    task = _task(scene_dir)
    expected = "bf16" if bf16_uses_amx() else "fp32"
    assert task.field.density_mlp.precision == task.field.color_mlp.precision == expected
    assert _task(scene_dir, precision="fp32").field.color_mlp.precision == "fp32"
    with pytest.raises(NgpError, match="precision must be auto, fp32 or bf16"):
        _task(scene_dir, precision="fp16")
