"""Per-image appearance embeddings: on by default for real captures only, each training image's
vector changes that image's colours in training, held-out views use the mean vector (reported in
the eval JSON), checkpoints round-trip and resume stays bit-exact."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tiny_run import build_task

from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate
from ngpkit.fields.appearance import HELD_OUT, REAL_CAPTURE_DIM
from ngpkit.runio import load_checkpoint
from ngpkit.tasks.ngp_sampling import Drawn

TINY = {"n_levels": 4, "log2_T": 12, "model.n_max": 64, "target_samples": 1 << 11, "val_views": 1}


@pytest.fixture(scope="module")
def real(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("ff") / "scene", res=16, views=8, layout="forward-facing")


@pytest.fixture(scope="module")
def blender(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("obj") / "scene", res=16, views=6)


def test_on_for_real_captures_off_for_objects(real, blender):
    assert build_task("ngp", real, **TINY)[0].appearance.codes.shape == (7, REAL_CAPTURE_DIM)  # 7 training views
    assert build_task("ngp", blender, **TINY)[0].appearance is None
    assert build_task("ngp", real, appearance_dim=0, **TINY)[0].appearance is None
    assert build_task("ngp", blender, appearance_dim=4, **TINY)[0].appearance.codes.shape[1] == 4


def test_each_image_has_its_own_colour_in_training(real):
    task = build_task("ngp", real, **TINY)[0]
    with torch.no_grad():
        task.appearance.codes.normal_(generator=torch.Generator().manual_seed(0))
    samples = SimpleNamespace(ray_indices=torch.arange(50) % 5)  # 50 samples on 5 rays
    points, dirs = torch.rand(50, 3), torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    first, second = (torch.full((5,), int(v)) for v in task.scene.train_indices()[:2])
    _, rgb_a = task._training_field_fn(first, Drawn(samples, 50))(points, dirs)
    _, rgb_b = task._training_field_fn(second, Drawn(samples, 50))(points, dirs)
    assert (rgb_a - rgb_b).abs().max() > 1e-3
    # a training step's loss reaches the vectors of exactly the images in its batch
    generator = torch.Generator().manual_seed(2)
    drawn = task.pixel_sampler.sample(task.n_rays, torch.Generator().manual_seed(2)).view  # what the step draws first
    task.train_step(0, generator).loss.backward()
    grad = task.appearance.codes.grad.abs().sum(dim=1)
    used = torch.zeros(len(grad), dtype=torch.bool)
    used[task.appearance.rows[torch.unique(drawn)]] = True
    assert (grad[used] > 0).any() and torch.all(grad[~used] == 0)


def test_held_out_views_use_the_mean_vector(real):
    task = build_task("ngp", real, **TINY)[0]
    with torch.no_grad():
        task.appearance.codes.normal_(generator=torch.Generator().manual_seed(0))
    points, dirs = torch.rand(50, 3), torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    _, rgb = task._field_fn(points, dirs)
    _, expect = task.field(points, dirs, task.appearance.codes.mean(0).expand(50, -1))
    torch.testing.assert_close(rgb, expect, rtol=0, atol=0)
    assert task.appearance_protocol == HELD_OUT


def test_checkpoints_round_trip_and_resume_is_exact(real, tmp_path):
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
    common = ["--method", "ngp", *sets, "--no-progress", "--val-every", "0"]
    assert ngp(["train", str(real), *common, "--steps", "16", "--out", str(tmp_path / "a")]) == 0
    assert ngp(["train", str(real), *common, "--steps", "8", "--out", str(tmp_path / "b")]) == 0
    assert ngp(["train", "--resume", str(tmp_path / "b"), "--steps", "16", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    codes = a["task"]["appearance"]["codes"]
    assert codes.abs().sum() > 0  # trained away from zero
    assert torch.equal(codes, b["task"]["appearance"]["codes"])
    task = build_task("ngp", real, **TINY)[0]
    task.load_state_dict(a["task"])
    assert torch.equal(task.appearance.codes.detach(), codes)
    report = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert report["final"]["step"] == 16
    assert ngp(["eval", str(tmp_path / "a")]) == 0
    evaluation = json.loads(next((tmp_path / "a").glob("eval_*/metrics.json")).read_text())
    assert evaluation["appearance"] == HELD_OUT
