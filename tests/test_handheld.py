"""Handheld captures (docs/design.md, "Handheld captures"): the synthetic handheld layout, the
near-camera gradient scaling that keeps floaters from forming in front of the training cameras,
per-image pose refinement in training, and the floater report of `ngp eval`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_run import build_task

from ngpkit.cli import main as ngp
from ngpkit.data import load_scene
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.runio import load_checkpoint
from ngpkit.tasks.ngp_rays import MarchedRays
from ngpkit.tasks.ngp_sampling import Drawn
from ngpkit.tasks.radiance import RadianceTask
from ngpkit.volume import RenderOutput

TINY = {"n_levels": 4, "log2_T": 12, "model.n_max": 64, "target_samples": 1 << 11, "val_views": 1}


@pytest.fixture(scope="module")
def handheld(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("hh") / "scene", res=12, views=10, layout="handheld")


def test_handheld_layout_is_an_unbounded_instant_ngp_capture(handheld):
    scene = load_scene(handheld)
    assert scene.format == "instant-ngp" and scene.kind == "unbounded" and scene.extent_scale == 4
    assert scene.images[0].shape == (21, 12, 3)  # portrait, opaque
    centres = scene.cameras.c2w[:, :3, 3].double().numpy()
    distance = np.linalg.norm(centres - 0.5, axis=1)
    assert np.allclose(distance, 3.2 * 0.25, rtol=0.05)  # close to the subject, as a phone is
    assert list(scene.split_indices("test")) == [0, 8]
    with pytest.raises(NgpError, match="textured"):
        generate(handheld.parent / "other", res=12, views=10, layout="handheld", textured=True)


def test_gradient_scaling_defaults_by_kind(handheld, tmp_path):
    assert build_task("ngp", handheld, **TINY)[0].near_gradient_distance == 1.0
    blender = generate(tmp_path / "obj", res=8, views=4)
    assert build_task("ngp", blender, **TINY)[0].near_gradient_distance == 0.0
    assert build_task("ngp", handheld, near_gradient_distance=0.0, **TINY)[0].near_gradient_distance == 0.0


def test_training_gradients_are_scaled_by_distance_to_the_camera(handheld):
    """The field's outputs at each training sample get min(1, (t / d)^2) of the loss's gradient,
    t the sample's distance from its camera; the forward values are unchanged."""
    task = build_task("ngp", handheld, **TINY)[0]
    t_mids = torch.tensor([0.1, 0.3, 0.5, 0.9, 1.5, 3.0])
    samples = type("Samples", (), {"ray_indices": torch.zeros(6, dtype=torch.int64), "t_mids": t_mids})()
    gen = torch.Generator().manual_seed(5)
    sigma_leaf = torch.rand(6, generator=gen).requires_grad_()
    rgb_leaf = torch.rand(6, 3, generator=gen).requires_grad_()
    task._field_fn = lambda points, dirs, *rest: (sigma_leaf, rgb_leaf)  # observe what reaches the field
    views = torch.tensor([int(task.scene.train_indices()[0])])
    w_sigma, w_rgb = torch.randn(6, generator=gen), torch.randn(6, 3, generator=gen)
    sigma, rgb = task._training_field_fn(views, Drawn(samples, 6))(torch.zeros(6, 3), torch.zeros(6, 3))
    assert torch.equal(sigma, sigma_leaf) and torch.equal(rgb, rgb_leaf)
    ((sigma * w_sigma).sum() + (rgb * w_rgb).sum()).backward()
    scale = torch.tensor([0.01, 0.09, 0.25, 0.81, 1.0, 1.0])
    torch.testing.assert_close(sigma_leaf.grad, w_sigma * scale)
    torch.testing.assert_close(rgb_leaf.grad, w_rgb * scale[:, None])
    task.near_gradient_distance = 0.0  # off: the gradient passes unchanged
    sigma_leaf.grad = None
    sigma, _ = task._training_field_fn(views, Drawn(samples, 6))(torch.zeros(6, 3), torch.zeros(6, 3))
    (sigma * w_sigma).sum().backward()
    torch.testing.assert_close(sigma_leaf.grad, w_sigma)


def test_pose_refinement_trains_only_training_views_and_round_trips(handheld, tmp_path):
    task = build_task("ngp", handheld, pose_refine=True, **TINY)[0]
    assert task.pose_refinement.delta.shape == (len(task.scene.train_indices()), 6)
    groups = task.param_groups()
    assert groups[-1]["params"] == [task.pose_refinement.delta]
    assert math.isclose(groups[-1]["lr_scale"], task.config.optim.pose_lr / task.config.optim.lr)
    task.train_step(0, torch.Generator().manual_seed(0)).loss.backward()
    grad = task.pose_refinement.delta.grad
    assert grad is not None and grad.abs().sum() > 0 and torch.isfinite(grad).all()
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
    run = tmp_path / "run"
    assert ngp(["train", str(handheld), "--method", "ngp", *sets, "--set", "model.pose_refine=true",
                "--steps", "12", "--val-every", "0", "--no-progress", "--out", str(run)]) == 0
    delta = load_checkpoint(run)["task"]["pose_refinement"]["delta"]
    assert delta.abs().sum() > 0  # learned away from zero
    again = build_task("ngp", handheld, pose_refine=True, **TINY)[0]
    again.load_state_dict(load_checkpoint(run)["task"])
    assert torch.equal(again.pose_refinement.delta.detach(), delta)


def test_pose_refinement_is_rejected_in_ndc(tmp_path):
    ff = generate(tmp_path / "ff", res=12, views=8, layout="forward-facing")
    with pytest.raises(NgpError, match="pose_refine"):
        build_task("ngp", ff, pose_refine=True, ndc=True, **TINY)


class _Slab(RadianceTask):
    """Rays through a constant density between their near bound and the far bound given."""

    chunk = 97
    frame = type("F", (), {"scale": 1.0})()

    def __init__(self, scene, sigma: float, far_limit: float):
        super().__init__(scene, torch.device("cpu"))
        self.sigma, self.far_limit = sigma, far_limit

    def render_rays(self, origins, dirs, near, far):
        length = (torch.minimum(far, torch.full_like(far, self.far_limit)) - near).clamp_min(0)
        opacity = 1.0 - torch.exp(-self.sigma * length)
        return RenderOutput(rgb=torch.zeros(len(near), 3), depth=torch.zeros(len(near)), opacity=opacity)


def test_near_weight_share_is_the_closed_form_on_a_constant_density(handheld):
    scene = load_scene(handheld)
    task = _Slab(scene, sigma=2.0, far_limit=float(scene.far[0]))
    index = 0
    near, far = float(scene.near[index]), float(scene.far[index])
    whole = task.render_view(scene, index)
    share = task.near_weight_share(scene, index, whole["opacity"])
    cut = 0.1 * (far - near)
    expected = (1 - math.exp(-2.0 * cut)) / (1 - math.exp(-2.0 * (far - near)))
    assert share == pytest.approx(expected, rel=1e-5)
    assert task.near_weight_share(scene, index, np.zeros_like(whole["opacity"])) == 0.0


def test_eval_reports_the_near_weight_per_view(handheld, tmp_path, capsys):
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
    run = tmp_path / "run"
    assert ngp(["train", str(handheld), "--method", "ngp", *sets, "--steps", "8", "--val-every", "0",
                "--no-progress", "--out", str(run)]) == 0
    capsys.readouterr()
    assert ngp(["eval", str(run), "--split", "test", "--no-lpips"]) == 0
    text = capsys.readouterr().out
    assert "near weight" in text
    result = json.loads(next(run.glob("eval_test*/metrics.json")).read_text())
    shares = [v["near_weight"] for v in result["views"]]
    assert len(shares) == 2 and all(0.0 <= s <= 1.0 + 1e-6 for s in shares)
    assert result["mean"]["near_weight"] == pytest.approx(float(np.mean(shares)))
    assert "near_weight" in result["protocol"] and "| near weight |" in (run / "report.md").read_text()


def test_rays_start_part_of_the_way_to_the_subject_cube(handheld):
    task = build_task("ngp", handheld, sampler="proposal", **{"sampler.near_fraction": 0.5, "sampler.min_near": 0.2},
                      **TINY)[0]
    origins = torch.tensor([[0.5, -1.5, 0.5], [0.5, 0.4, 0.5], [2.5, -1.5, 0.5]])  # 1.5 before, inside, 2.5 away
    t_near, t_far = torch.zeros(3), torch.full((3,), 4.0)
    spacing = task.sampling.spacing_of(MarchedRays(origins, origins, t_near, t_far))
    expected = torch.tensor([0.75, 0.2, 0.5 * math.hypot(1.5, 1.5)])
    torch.testing.assert_close(spacing.t_near, expected)
    task.config.sampler.near_fraction = 0.0
    torch.testing.assert_close(task.sampling.spacing_of(MarchedRays(origins, origins, t_near, t_far)).t_near, torch.full((3,), 0.2))
