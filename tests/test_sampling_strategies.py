"""Instant-NGP's sampling strategies as objects (ngpkit.tasks.ngp_sampling): the registry, the
choice by config and scene kind, options of another strategy refused by name, and the worked
example (uniform stratified sampling) training a tiny scene through the same task."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from tiny_run import build_task, trainer, validator

import ngpkit.tasks.ngp as ngp_module
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.tasks.ngp_grid import GridSampling
from ngpkit.tasks.ngp_proposal import ProposalSampling
from ngpkit.tasks.ngp_sampling import Sampling
from ngpkit.tasks.ngp_samplings import SAMPLINGS
from ngpkit.tasks.ngp_uniform import UniformSampling

TINY = dict(n_levels=8, log2_T=14, n_max=256, target_samples=1 << 13, grid_resolution=32, grid_warmup=32,
            grid_every=8, val_views=2)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("strategies") / "scene", res=32, views=16)


def _task(scene_dir: Path, **overrides):
    return build_task("ngp", scene_dir, **{**TINY, **overrides})[0]


def test_the_registry_names_each_strategy_once():
    assert SAMPLINGS == {"grid": GridSampling, "proposal": ProposalSampling, "uniform": UniformSampling}
    for name, cls in SAMPLINGS.items():
        assert issubclass(cls, Sampling) and cls.name == name and cls.description and cls.verb


def test_the_strategy_follows_the_config_then_the_scene_kind(scene_dir):
    assert isinstance(_task(scene_dir).sampling, GridSampling)  # an object on a known background
    assert isinstance(_task(scene_dir, proposal=True).sampling, ProposalSampling)
    assert isinstance(_task(scene_dir, strategy="proposal").sampling, ProposalSampling)
    assert isinstance(_task(scene_dir, strategy="uniform").sampling, UniformSampling)
    with pytest.raises(NgpError, match="sampler.strategy must be one of grid, proposal, uniform, got 'cone'"):
        _task(scene_dir, strategy="cone")
    with pytest.raises(NgpError, match="sampler.proposal=true contradicts sampler.strategy=grid"):
        _task(scene_dir, strategy="grid", proposal=True)


@pytest.mark.parametrize(("strategy", "option", "value", "owner"), [
    ("uniform", "render_grid_threshold", 0.1, "occupancy-grid marching"),
    ("uniform", "render_proposal_samples", (8, 4), "proposal sampling"),
    ("proposal", "render_alpha_threshold", 0.0, "occupancy-grid marching"),  # 0 is a value, not "unset"
    ("grid", "render_samples_per_ray", 8, "proposal sampling"),
])
def test_an_option_of_another_strategy_is_an_error_naming_it(scene_dir, strategy, option, value, owner):
    with pytest.raises(NgpError, match=f"sampler.{option} apply to {owner}, but this object scene"):
        _task(scene_dir, strategy=strategy, **{option: value})


def test_uniform_sampling_trains_through_the_same_task(scene_dir, tmp_path):
    """The worked example: K stratified samples per ray between the box's bounds, no state; the
    task trains it like the others, and inference evaluates the field on exactly K per ray."""
    task = _task(scene_dir, strategy="uniform", samples_per_ray=48)
    check = validator(task)
    before = check(0, None)["psnr"]
    trainer(task, tmp_path / "run", 150, log_every=10).fit()
    after = check(150, None)["psnr"]
    assert after > before + 4.0, (before, after)
    seen = []
    geometry = task.field.geometry

    def counting(points):
        seen.append(points.shape[0])
        return geometry(points)

    task.field.geometry = counting
    o = torch.tensor([[0.5, 0.5, 3.0], [0.5, 2.0, 0.5]])
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0]]), dim=-1)
    with torch.no_grad():
        out = task.render_rays(o, d, torch.zeros(2), torch.full((2,), 10.0))
    assert seen == [2 * 48] and out.rgb.shape == (2, 3) and bool(torch.isfinite(out.rgb).all())


def test_the_task_names_no_strategy():
    """NgpTask composes a strategy it does not know: it imports no sampler module and no strategy
    class (only the interface and the registry's chooser)."""
    tree = ast.parse(Path(ngp_module.__file__).read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not any(m.startswith("ngpkit.samplers") for m in imported), imported
    assert not imported & {"ngpkit.tasks.ngp_grid", "ngpkit.tasks.ngp_proposal", "ngpkit.tasks.ngp_uniform"}
    assert "ngpkit.tasks.ngp_samplings" in imported
