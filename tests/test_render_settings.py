"""Render-time settings of a trained run (`--set sampler.render.*` on ngp render / eval / view):
they change what inference samples, nothing else of the run, are recorded with the evaluation,
and any other key, or one the scene's sampler would ignore, is a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tiny_run import count_geometry

from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate
from ngpkit.runs import open_run

TINY = {"n_levels": 4, "log2_T": 12, "model.n_max": 64, "target_samples": 1 << 11, "val_views": 1}
COMMON = [*(f"--set={k}={json.dumps(v)}" for k, v in TINY.items()), "--method", "ngp", "--no-progress",
          "--val-every", "0", "--steps", "12"]
# the object run's sampler, chosen by its kind (`sampler:auto`), at a tiny size
GRID = ["sampler:grid", "--sampler.resolution", "16", "--sampler.warmup", "8", "--sampler.update-every", "4"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A forward-facing run (proposal networks, 64 / 32 then 32 samples per ray) and an object run
    (the occupancy grid)."""
    root = tmp_path_factory.mktemp("render_settings")
    out = {}
    for layout in ("forward-facing", "object"):
        scene = generate(root / f"{layout}_scene", res=16, views=8, layout=layout)
        sampler = GRID if layout == "object" else []
        assert ngp(["train", str(scene), *COMMON, "--out", str(root / layout), *sampler]) == 0
        out[layout] = root / layout
    return out


def test_fewer_samples_reach_the_field_and_the_trained_counts_stay(runs):
    settings = {"sampler.render.samples": [8, 4], "sampler.render.field_samples": 4}
    task = open_run(runs["forward-facing"], render_settings=settings).task
    assert task.sampling.render_samples == ((8, 4), 4)
    assert tuple(task.config.sampler.samples) == (64, 32) and task.config.sampler.field_samples == 32
    seen = count_geometry(task.field)
    o, d = torch.zeros(10, 3), torch.nn.functional.normalize(torch.randn(10, 3) * 0.1 + torch.tensor([0.0, 0.0, -1.0]),
                                                            dim=-1)
    task.render_rays(o, d, torch.full((10,), 0.5), None)
    assert seen == [10 * 4]
    with torch.no_grad():  # training draws the trained counts whatever the render settings
        proposed = task.sampling.proposed(task.rays.march(o, d, torch.full((10,), 0.5)), torch.Generator().manual_seed(0))
    assert proposed.t_edges.shape == (10, 33) and [h[1].shape[1] for h in proposed.histograms] == [64, 32]


def test_eval_records_its_render_settings_beside_the_full_evaluation(runs):
    run = runs["forward-facing"]
    assert ngp(["eval", str(run), "--no-lpips"]) == 0
    assert ngp(["eval", str(run), "--no-lpips", "--set", "sampler.render.field_samples=4",
                "--set", "sampler.render.samples=[8, 4]"]) == 0
    recorded = json.loads((run / "evaluations.json").read_text())
    split = next(key for key in recorded if " " not in key)
    full = json.loads((run / f"eval_{split}" / "metrics.json").read_text())
    fast = json.loads((run / f"eval_{split}_field_samples4_samples8-4" / "metrics.json").read_text())
    settings = {"sampler.render.field_samples": 4, "sampler.render.samples": [8, 4]}
    assert "render_settings" not in full and fast["render_settings"] == settings
    assert fast["mean"]["psnr"] != full["mean"]["psnr"]  # another image: the setting took effect
    # the preview is recorded under its own name, labelled with its settings; the full figure stays
    shown = f"{split} (sampler.render.field_samples=4, sampler.render.samples=[8, 4])"
    assert set(recorded) == {split, shown}
    assert recorded[split]["mean"] == full["mean"] and recorded[shown]["render_settings"] == settings
    assert "sampler.render.field_samples=4" in recorded[shown]["label"]
    assert "sampler.render.field_samples=4" in (run / "report.md").read_text()


@pytest.mark.parametrize("layout, key, message", [
    ("forward-facing", "model.n_levels=3", "--set model.n_levels: not a render-time setting; a trained run takes "
                                           "sampler.render.field_samples, sampler.render.samples, sampler.render.stride"),
    ("forward-facing", "sampler.render.field_samples=0", "--set sampler.render.field_samples: must be at least 1"),
    ("forward-facing", "sampler.render.samples=[8]", "render.samples (8,) and n_max (128, 256) "
                                                     "need one entry per proposal network"),
    ("object", "sampler.render.field_samples=8", "sampler.render.field_samples is a setting of sampler:proposal, "
                                                 "and this config's sampler is sampler:grid"),
])
def test_other_keys_and_ignored_settings_are_errors(runs, tmp_path, capsys, layout, key, message):
    out = tmp_path / "renders"
    assert ngp(["render", str(runs[layout]), "--views", "0", "--out", str(out), "--set", key]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ngp: error: ") and message in err, err
    assert not out.exists()


@pytest.mark.parametrize("command", ["eval", "render"])
def test_workers_get_every_render_setting(command):
    """--nproc relaunches the command line that parses back to the same options, repeated --set included."""
    from ngpkit.cli import build_parser
    from ngpkit.commands.parallel import worker_argv

    sets = ["--set", "sampler.render.field_samples=4", "--set", "sampler.render.samples=[8, 4]"]
    args = build_parser().parse_args([command, "RUN", *sets, "--nproc", "2"])
    again = build_parser().parse_args([command, *worker_argv(args)])
    assert again.set == ["sampler.render.field_samples=4", "sampler.render.samples=[8, 4]"]
    assert again.nproc == 1 and str(again.run) == "RUN"


def bench_frames_json(argv: list[str], capsys) -> dict:
    assert ngp(["bench", "frames", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_bench_frames_times_and_scores_each_variant(runs, capsys):
    """`ngp bench frames`: every variant renders every chosen view once per round, and its PSNR is
    that of the same view rendered on its own with the same settings."""
    run = runs["forward-facing"]
    result = bench_frames_json([str(run), "--samples", "trained", "--samples", "8,4/4", "--split", "train",
                                "--views", "0,2", "--repeats", "2"], capsys)
    trained, fast = result["variants"]
    assert [trained["label"], fast["label"]] == ["trained", "8,4/4"] and result["repeats"] == 2
    assert len(trained["seconds"]) == len(fast["seconds"]) == 4 and trained["ratio"] == 1.0
    assert fast["settings"] == {"sampler.render.samples": [8, 4], "sampler.render.field_samples": 4}
    for row, settings in ((trained, None), (fast, fast["settings"])):
        opened = open_run(run, render_settings=settings)
        scene = opened.scene
        for view, psnr in zip(result["views"], row["psnr"]):
            rgb = opened.task.render_view(scene, view)["rgb"]
            mse = float(((rgb - scene.image_float(view)) ** 2).mean())
            assert psnr == pytest.approx(-10 * torch.log10(torch.tensor(mse)).item(), abs=1e-4)
    assert fast["psnr"] != trained["psnr"]  # the variant's setting took effect
    assert result["views"] == [int(i) for i in open_run(run).scene.split_indices("train")[0:3:2]]
    machine = result["machine"]  # what else ran and whether the machine's speed held (ngpkit.bench.machine)
    assert machine["before"]["gemm_gflops"] > 0 and machine["after"]["reads_per_s"] > 0 and machine["seconds"] > 0
    assert machine["others_share"] is None or 0.0 <= machine["others_share"] <= 1.0


@pytest.mark.parametrize("layout, argv, message", [
    ("forward-facing", ["--samples", "8,4"], "--samples expects 'trained' or proposal counts and the field's"),
    ("forward-facing", ["--samples", "8,x/4"], "--samples expects 'trained'"),
    ("forward-facing", ["--repeats", "0"], "--repeats must be at least 1, got 0"),
    ("forward-facing", ["--views", "99"], "--views [99] outside the test split"),
    ("object", ["--samples", "8,4/4"], "sampler.render.samples is a setting of sampler:proposal, and this config's "
                                       "sampler is sampler:grid"),
    ("object", ["--samples", "8,4/4"], "ngp: error: --samples 8,4/4: "),
])
def test_bench_frames_bad_input_is_one_line(runs, capsys, layout, argv, message):
    assert ngp(["bench", "frames", str(runs[layout]), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ngp: error: ") and message in err and "Traceback" not in err, err
