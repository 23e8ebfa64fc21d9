"""Every config field of every method has a rule (type and range), applied whenever a config is
built: bad values are one-line errors naming the field before any work, from `--set`, the
generated options, presets, the Python API and an edited config.json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from ngpkit import cli
from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError, RunError
from ngpkit.runs import read_run
from ngpkit.tasks import METHOD_NAMES, build_config, get_method
from ngpkit.tasks.config import apply_overrides, field_paths, from_dict, to_dict, union_sections
from ngpkit.tasks.validation import rule_for, validate_config


def variants(method: str) -> list:
    """The method's default config and, for each tagged-union section (Instant-NGP's sampler),
    one config per other variant of it."""
    config = get_method(method).default_config()
    out = [config]
    for path, (_, _, options) in union_sections(config).items():
        out += [apply_overrides(config, {path: tag}) for tag in options if tag != getattr(
            union_sections(config)[path][0], union_sections(config)[path][1]).strategy]
    return out


def leaves(method: str):
    """(config, dotted path, section, field name) of every field of every variant of the method."""
    return [(config, path, section, f.name) for config in variants(method)
            for path, (section, f) in field_paths(config).items()]


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_every_field_of_every_method_has_a_rule(method):
    missing = [path for _, path, section, name in leaves(method) if rule_for(section, name) is None]
    assert not missing, f"state a range on the type of these fields of {method}: {missing}"


def test_every_sampler_of_instant_ngp_is_checked():
    assert {type(config.sampler).strategy for config in variants("ngp")} == {"auto", "grid", "proposal", "uniform"}


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_defaults_presets_and_ablations_are_valid(method):
    m = get_method(method)
    validate_config(m.default_config())
    for preset in m.presets:
        build_config(m, preset)
    for ablation in m.ablations:
        build_config(m, None, [ablation])


def _replace_element(default, value):
    return [value, *list(default or ())[1:]]  # an optional list (None by default): a list of one


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_every_rule_refuses_values_just_outside_it(method):
    checked = 0
    for config, path, section, name in leaves(method):
        rule = rule_for(section, name)
        default = getattr(section, name)
        for bad in rule.violations():
            value = _replace_element(default, bad) if rule.each else bad
            with pytest.raises(NgpError, match=f"--set {path}: ") as err:
                apply_overrides(config, {path: value})
            assert "\n" not in str(err.value)
            checked += 1
    assert checked >= 20


@pytest.mark.parametrize("key, value, message", [
    ("lr", -1, "optim.lr: must be above 0, got -1"),
    ("lr", float("nan"), "optim.lr: expected a finite number, got nan"),
    ("lr", "abc", "optim.lr: expected a finite number, got 'abc'"),
    ("hidden", -1, "model.hidden: must be at least 1, got -1"),
    ("steps", 0, "loop.steps: must be at least 1, got 0"),
    ("steps", 2.5, "loop.steps: expected an integer"),
    ("max_minutes", -1, "loop.max_minutes: must be above 0"),
    ("checkpoint_minutes", -5, "loop.checkpoint_minutes: must be at least 0"),
    ("seed", 2**40, "loop.seed: must be in"),
    ("betas", [0.9, 1.5], "optim.betas: element 1 must be in [0, 1), got 1.5"),
    ("n_min", 4096, "model.n_min: n_min (4096) must not exceed n_max (2048)"),
    ("max_rays", 8, "rays.min_rays: min_rays (64) must not exceed max_rays (8)"),
    ("log2_T", 31, "model.log2_T: must be in [1, 30], got 31"),
])
def test_bad_values_name_the_field(key, value, message):
    with pytest.raises(NgpError, match="^" + re.escape(f"--set {message}")):
        build_config(get_method("ngp"), overrides={key: value})


def test_relations_of_other_methods():
    with pytest.raises(NgpError, match="skip_layer [(]8[)] must be below layers [(]8[)]"):
        build_config(get_method("nerf"), overrides={"skip_layer": 8})
    with pytest.raises(NgpError, match="crop .*inside the image"):
        build_config(get_method("image"), overrides={"crop": [0.9, 0.1, 0.2]})
    build_config(get_method("image"), overrides={"n_max": 0})  # 0: the image's larger side
    with pytest.raises(NgpError, match=re.escape("--set model.n_min: n_min (16) must not exceed n_max (8)")):
        build_config(get_method("sdf"), overrides={"n_max": 8})
    with pytest.raises(NgpError, match="eval.mesh_resolution: must be at least 2 or 0 [(]no mesh[)], got 1"):
        build_config(get_method("sdf"), overrides={"mesh_resolution": 1})


def test_from_dict_validates_an_edited_config(tmp_path):
    values = to_dict(get_method("ngp").default_config())
    values["loop"]["steps"] = -5
    with pytest.raises(NgpError, match=r"^config\.loop\.steps: must be at least 1, got -5$"):
        from_dict(get_method("ngp").config_cls, values)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"format": 2, "method": "ngp", "config": values}))
    (run / "frame.json").write_text("{}")
    with pytest.raises(RunError, match=r"config\.json: config\.loop\.steps: must be at least 1"):
        read_run(run)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("cfg") / "scene", res=16, views=6)


@pytest.mark.parametrize("args, message", [
    (["--set", "lr=-1"], "--set optim.lr: must be above 0, got -1"),
    (["--set", "lr=NaN"], "--set optim.lr: expected a finite number, got nan"),
    (["--set", "lr=abc"], "--set optim.lr: expected a finite number, got 'abc'"),
    (["--set", "hidden=-1"], "--set model.hidden: must be at least 1, got -1"),
    (["--steps", "0"], "config.loop.steps: must be at least 1, got 0"),
    (["--steps", "-5"], "config.loop.steps: must be at least 1, got -5"),
    (["--max-minutes", "-1"], "config.loop.max_minutes: must be above 0, got -1"),
    (["--lr", "nan"], "config.optim.lr: expected a finite number, got nan"),
    (["--checkpoint-minutes", "-1"], "config.loop.checkpoint_minutes: must be at least 0, got -1"),
])
def test_cli_bad_values_are_one_line_before_any_work(scene, tmp_path, capsys, args, message):
    run = tmp_path / "run"
    assert cli.main(["train", str(scene), "--out", str(run), "--no-progress", *args]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"ngp: error: {message}\n" and "loading" not in captured.out + captured.err
    assert not run.exists()


def test_cli_resume_limits_are_validated(tmp_path, capsys):
    from tiny_run import make_tiny_run

    run = make_tiny_run(tmp_path, steps=3)
    assert cli.main(["train", "--resume", str(run), "--steps", "9", "--val-every", "-3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ngp: error: ") and err.endswith("loop.val_every: must be at least 0, got -3\n")
    assert err.count("\n") == 1
