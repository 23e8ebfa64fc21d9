"""Instant-NGP's sampling strategies as objects (ngpkit.tasks.ngp_sampling): the registry, the
choice by config (a tagged union: `sampler:grid`, `sampler:proposal`, `sampler:uniform`) and by
scene kind (`sampler:auto`), options of another strategy refused by name on the command line and
in `--set`, and the worked example (uniform stratified sampling) training a tiny scene through
the same task."""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import pytest
import torch
from tiny_run import build_task, count_geometry, trainer, validator

import ngpkit.tasks.ngp as ngp_module
from ngpkit.cli import main as ngp
from ngpkit.commands.train import parse
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.tasks.ngp_grid import GridSamplerConfig, GridSampling
from ngpkit.tasks.ngp_proposal import ProposalSampling
from ngpkit.tasks.ngp_sampling import Sampling
from ngpkit.tasks.ngp_samplings import SAMPLER_CONFIGS, SAMPLINGS, AutoSamplerConfig
from ngpkit.tasks.ngp_uniform import UniformSampling

TINY = {"n_levels": 8, "log2_T": 14, "model.n_max": 256, "target_samples": 1 << 13, "val_views": 2}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("strategies") / "scene", res=32, views=16)


def _task(scene_dir: Path, **overrides):
    return build_task("ngp", scene_dir, **{**TINY, **overrides})[0]


def test_the_registry_names_each_strategy_once():
    assert SAMPLINGS == {"grid": GridSampling, "proposal": ProposalSampling, "uniform": UniformSampling}
    for name, cls in SAMPLINGS.items():
        assert issubclass(cls, Sampling) and cls.name == name and cls.description
        assert cls.config_cls.strategy == name and dataclasses.is_dataclass(cls.config_cls)
    assert SAMPLER_CONFIGS == (AutoSamplerConfig, *(cls.config_cls for cls in SAMPLINGS.values()))


def test_the_strategy_follows_the_config_then_the_scene_kind(scene_dir):
    auto = _task(scene_dir)  # an object on a known background: the grid, and the task's config says so
    assert isinstance(auto.sampling, GridSampling) and isinstance(auto.config.sampler, GridSamplerConfig)
    assert isinstance(_task(scene_dir, sampler="proposal").sampling, ProposalSampling)
    assert isinstance(_task(scene_dir, sampler="uniform").sampling, UniformSampling)
    with pytest.raises(NgpError, match="--set sampler: expected one of auto, grid, proposal, uniform, got 'cone'"):
        _task(scene_dir, sampler="cone")


@pytest.mark.parametrize(("strategy", "option", "owner"), [
    ("uniform", "sampler.render.grid_threshold", "grid"),
    ("grid", "sampler.render.stride", "proposal"),
    ("auto", "sampler.compact", "grid"),
    ("proposal", "sampler.warmup", "grid"),
])
def test_an_option_of_another_strategy_is_an_error_naming_it(scene_dir, strategy, option, owner):
    with pytest.raises(NgpError, match=f"{option} is a setting of sampler:{owner}, and this config's sampler is "
                                       f"sampler:{strategy}"):
        _task(scene_dir, sampler=strategy, **{option: 1})


def test_the_command_line_spells_each_strategy_as_a_subcommand(scene_dir, capsys):
    """`sampler:NAME` then its options (in any order with the others); another strategy's option
    after it is refused before any data is read."""
    request = parse([str(scene_dir), "sampler:grid", "--sampler.compact", "True", "--sampler.render.grid-threshold", "0.1",
                     "--steps", "7"])
    assert isinstance(request.config.sampler, GridSamplerConfig) and request.config.sampler.compact is True
    assert request.config.sampler.render.grid_threshold == 0.1 and request.config.loop.steps == 7
    request = parse([str(scene_dir), "--steps", "7", "sampler:proposal", "--sampler.samples", "16", "8"])
    assert request.config.sampler.samples == (16, 8) and request.config.sampler.field_samples == 32
    assert isinstance(parse([str(scene_dir)]).config.sampler, AutoSamplerConfig)
    with pytest.raises(SystemExit):
        parse([str(scene_dir), "sampler:proposal", "--sampler.compact"])
    assert "--sampler.compact" in capsys.readouterr().err
    with pytest.raises(NgpError, match="samples .16, 8, 4. and n_max .128, 256. need one entry per proposal network"):
        parse([str(scene_dir), "sampler:proposal", "--sampler.samples", "16", "8", "4"])


def test_a_run_saves_the_strategy_its_scene_chose(scene_dir, tmp_path):
    """`sampler:auto` is settled when the run starts: config.json names the strategy (and takes its
    render-time settings on reopening)."""
    assert ngp(["train", str(scene_dir), *(f"--set={k}={json.dumps(v)}" for k, v in TINY.items()), "--steps", "2",
                "--val-every", "0", "--no-progress", "--loop.no-tensorboard", "--out", str(tmp_path / "run")]) == 0
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]["sampler"]
    assert saved["strategy"] == "grid" and saved["render"] == {"alpha_threshold": None, "grid_threshold": None,
                                                                 "fused": True}


def test_uniform_sampling_trains_through_the_same_task(scene_dir, tmp_path):
    """The worked example: K stratified samples per ray between the box's bounds, no state; the
    task trains it like the others, and inference evaluates the field on exactly K per ray."""
    task = _task(scene_dir, sampler="uniform", **{"sampler.samples": 48})
    check = validator(task)
    before = check(0, None)["psnr"]
    trainer(task, tmp_path / "run", 150, log_every=10).fit()
    after = check(150, None)["psnr"]
    assert after > before + 4.0, (before, after)
    seen = count_geometry(task.field)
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
