"""Runs that travel (RUN/scene.json: render, export and view without the dataset) and records
that stay true (environment, `ngp eval` in the report, `ngp runs` for every method)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from tiny_run import make_tiny_run

from ngpkit.cli import main
from ngpkit.commands.common import open_radiance_run
from ngpkit.errors import RunError
from ngpkit.runs import open_run
from ngpkit.runs.scene_file import SCENE, read_scene, scene_from_dict, scene_to_dict


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("travel"), steps=20)


def copy_run(run, tmp_path):
    """The run and its dataset copied under tmp_path: (run copy, dataset copy)."""
    scene = tmp_path / "scene"
    shutil.copytree(run.parent / "scene", scene)
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    config = json.loads((copy / "config.json").read_text())
    config["config"]["data"]["path"] = str(scene)
    (copy / "config.json").write_text(json.dumps(config))
    return copy, scene


def test_scene_file_holds_the_cameras_exactly(trained):
    stored = read_scene(trained)
    loaded = open_run(trained).info.method.load_data(open_run(trained).info.config)
    assert len(stored.images) == 0 and stored.names == loaded.names
    for name in ("c2w", "fx", "fy", "cx", "cy", "width", "height", "model", "dist"):
        assert torch.equal(getattr(stored.cameras, name), getattr(loaded.cameras, name)), name
    assert {k: v.tolist() for k, v in stored.splits.items()} == {k: v.tolist() for k, v in loaded.splits.items()}
    np.testing.assert_array_equal(stored.near, loaded.near)
    np.testing.assert_array_equal(stored.far, loaded.far)
    np.testing.assert_array_equal(stored.aabb, loaded.aabb)
    assert (stored.kind, stored.background, stored.extent_scale) == (loaded.kind, loaded.background,
                                                                    loaded.extent_scale)
    assert stored.normalization.to_dict() == loaded.normalization.to_dict()
    again = scene_from_dict(scene_to_dict(stored), "again")
    assert torch.equal(again.cameras.c2w, stored.cameras.c2w)


def test_malformed_scene_files_name_the_file_and_field(trained, tmp_path):
    d = json.loads((trained / SCENE).read_text())
    del d["cameras"]["fx"]
    with pytest.raises(RunError, match=r"x/scene.json: missing field 'fx'"):
        scene_from_dict(d, "x/scene.json")
    d = json.loads((trained / SCENE).read_text())
    d["near"] = d["near"][:-1]
    with pytest.raises(RunError, match=r"x/scene.json: 8 names but 8 cameras, 7 near and 8 far values"):
        scene_from_dict(d, "x/scene.json")
    with pytest.raises(RunError, match=r"not a scene file of this ngpkit version \(format 7, expected 1\)"):
        scene_from_dict({"format": 7}, "x/scene.json")


def test_render_export_and_view_after_the_dataset_moved(trained, tmp_path, capsys):
    run, scene = copy_run(trained, tmp_path)
    before = tmp_path / "before"
    assert main(["render", str(run), "--split", "test", "--out", str(before), "--no-progress"]) == 0
    shutil.move(scene, tmp_path / "moved-away")
    after = tmp_path / "after"
    assert main(["render", str(run), "--split", "test", "--out", str(after), "--no-progress"]) == 0
    names = sorted(p.name for p in before.iterdir())
    assert names == sorted(p.name for p in after.iterdir()) and len(names) == 3
    for name in names:  # the same cameras, so the same pixels
        assert np.array_equal(np.asarray(Image.open(before / name)), np.asarray(Image.open(after / name))), name
    assert main(["render", str(run), "--path", "orbit", "--frames", "2", "--res", "16", "--out",
                 str(tmp_path / "orbit"), "--no-progress"]) == 0
    assert len(list((tmp_path / "orbit" / "rgb").glob("frame_*.png"))) == 2
    assert main(["export", "pointcloud", str(run), "--out", str(tmp_path / "cloud.ply"), "--every", "4",
                 "--min-opacity", "0"]) == 0
    assert len(trimesh.load(tmp_path / "cloud.ply").vertices) > 0
    task, viewed = open_radiance_run(run, None, "cpu", "view")  # what `ngp view` opens
    assert len(viewed.images) == 0 and len(viewed.rig()) == len(viewed.train_indices())
    # scoring needs the images: a clear error, then --data points at the new place
    capsys.readouterr()
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert f"{run}: its data {scene} is not there any more (moved?); pass --data NEW_PATH" in err
    assert main(["eval", str(run), "--data", str(tmp_path / "moved-away"), "--no-lpips"]) == 0


def test_run_records_how_it_ran(trained):
    env = json.loads((trained / "config.json").read_text())["environment"]
    assert env["resolution"] == "24x24" and env["device"] == "cpu" and env["precision"] in ("fp32", "bf16")
    assert env["backend"] in ("native", "torch") and env["threads"] == torch.get_num_threads()
    assert env["ngpkit"] and env["torch"] == torch.__version__ and len(env["started"]) == 19


def test_eval_adds_its_result_to_the_report(trained, tmp_path, capsys):
    run, _ = copy_run(trained, tmp_path)
    assert main(["train", "--resume", str(run), "--steps", "21", "--no-progress"]) == 0  # writes report.md
    assert "## Evaluation (`ngp eval`)" not in (run / "report.md").read_text()
    elsewhere = tmp_path / "scores"
    assert main(["eval", str(run), "--split", "val", "--no-lpips", "--out", str(elsewhere)]) == 0
    result = json.loads((elsewhere / "metrics.json").read_text())
    report = json.loads((run / "report.json").read_text())
    entry = report["evaluations"]["val"]
    assert entry["mean"] == result["mean"] and entry["views"] == 1 and entry["every"] == 1
    assert entry["out"] == str(elsewhere) and entry["label"] == "val"
    md = (run / "report.md").read_text()
    assert f"| val | 1 | {result['mean']['psnr']:.4g} |" in md
    assert json.loads((run / "evaluations.json").read_text())["val"] == entry
    # the labelled comparison: ground truth | ours | depth with its colour bar, enlarged to be legible
    stem = result["views"][0]["name"].replace("/", "_")
    compare = np.asarray(Image.open(elsewhere / f"{stem}_compare.png"))
    assert compare.shape[0] >= 128 + 18 and compare.shape[1] > 3 * 128
    assert "Traceback" not in capsys.readouterr().err
    # trained on after the evaluation: `ngp runs` says which step the evaluation scored
    assert main(["train", "--resume", str(run), "--steps", "23", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["runs", str(tmp_path)]) == 0
    line = capsys.readouterr().out.splitlines()[2]  # the header, its rule, the run
    assert "val (1 views at step 21)" in line and " 23 " in line


def test_ngp_runs_lists_every_method_with_what_each_figure_means(trained, tmp_path, capsys):
    root = tmp_path / "runs"
    shutil.copytree(trained, root / "nerf")
    src = tmp_path / "tiny.png"
    Image.fromarray((np.random.default_rng(0).random((16, 16, 3)) * 255).astype(np.uint8)).save(src)
    tiny = ["--model.n-levels", "4", "--log2-T", "12", "--model.n-min", "4", "--model.precision", "fp32",
            "--no-progress"]
    assert main(["image", "fit", str(src), "--out", str(root / "image"), "--steps", "5", "--sampler.batch", "256",
                 *tiny]) == 0
    mesh = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=1.0).export(mesh)
    assert main(["sdf", "fit", str(mesh), "--out", str(root / "sdf"), "--steps", "5", "--sampler.batch", "1024",
                 "--eval.mesh-resolution", "16", "--eval.points", "4096", *tiny]) == 0
    shutil.copytree(trained, root / "crashed")  # config and frame written, then the start failed
    for name in ("checkpoint.pt", "metrics.json", "metrics.jsonl"):
        (root / "crashed" / name).unlink()
    capsys.readouterr()
    assert main(["runs", str(root), "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == {"nerf", "image", "sdf", "crashed"}
    assert rows["nerf"]["val_on"] == "val (1 views)" and rows["nerf"]["resolution"] == "24x24"
    assert rows["image"]["resolution"] == "16x16" and rows["image"]["psnr"] is not None
    assert rows["image"]["val_on"] == "the image"
    assert rows["sdf"]["iou"] is not None and rows["sdf"]["resolution"] is None
    assert rows["crashed"]["status"] == "failed start" and rows["nerf"]["status"] == "finished"
    assert all(len(r["date"]) == 19 for r in rows.values())
    assert main(["runs", str(root)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[-3:] == ["res", "date", "status"]
    assert any(line.startswith("crashed") and line.endswith("failed start") for line in table)
    assert any(line.startswith("sdf ") and f"{rows['sdf']['iou']:.4f}" in line for line in table)
    assert main(["runs", str(root), "--hide-failed"]) == 0
    assert not any(line.startswith("crashed") for line in capsys.readouterr().out.splitlines())


# the flat sampler section Instant-NGP runs saved before it was split (ngpkit.tasks.ngp_saved)
FLAT_SAMPLER = {
    "target_samples": 65536, "compact": None, "compact_round": 16, "alpha_threshold": 0.01,
    "render_alpha_threshold": None, "render_grid_threshold": 0.1, "initial_rays": None, "min_rays": 64,
    "max_rays": 65536, "random_background": True, "pixel_jitter": False, "grid_resolution": 64, "grid_every": 16,
    "grid_warmup": 256, "grid_decay": 0.95, "grid_threshold": 0.01, "cone_angle": None, "max_samples_per_ray": 1024,
    "ndc": False, "strategy": None, "proposal": None, "proposal_samples": [48, 24], "proposal_n_max": [128, 256],
    "samples_per_ray": 24, "proposal_min_near": 0.2, "proposal_anneal_steps": 0, "proposal_near_fraction": 0.5,
    "proposal_loss": 1.0, "render_proposal_stride": 4, "render_proposal_samples": None,
    "render_samples_per_ray": 16, "near_gradient_distance": None, "distortion": 1e-3}


def test_runs_saved_with_the_flat_sampler_section_reopen_as_they_were_trained():
    """Runs saved before the sampler section was split keep what they trained with: the strategy
    the config named, or the scene's kind chose (scene.json), with its values moved to their new
    places; runs older still, without `sampler.proposal`, marched the occupancy grid."""
    from ngpkit.tasks import get_method
    from ngpkit.tasks.config import from_dict, to_dict
    from ngpkit.tasks.ngp import NgpConfig
    from ngpkit.tasks.ngp_grid import GridSamplerConfig
    from ngpkit.tasks.ngp_proposal import ProposalSamplerConfig
    from ngpkit.tasks.ngp_samplings import AutoSamplerConfig

    method = get_method("ngp")
    saved = {**to_dict(NgpConfig()), "sampler": dict(FLAT_SAMPLER)}
    del saved["rays"], saved["regularize"]

    def upgraded(values: dict, kind: str | None) -> NgpConfig:
        return from_dict(NgpConfig, method.upgrade_saved_config(values, kind))

    real = upgraded(saved, "forward-facing")  # the scene chose the proposal networks
    assert real.sampler == ProposalSamplerConfig(samples=(48, 24), field_samples=24,
                                                 render=dataclasses.replace(real.sampler.render, field_samples=16))
    assert real.rays.max_rays == 65536 and real.regularize.distortion == 1e-3
    assert upgraded(saved, "object").sampler == GridSamplerConfig(resolution=64, render=dataclasses.replace(
        GridSamplerConfig().render, grid_threshold=0.1))
    assert isinstance(upgraded(saved, None).sampler, AutoSamplerConfig)  # no scene.json: the scene decides again
    assert saved["sampler"] == FLAT_SAMPLER  # the saved dict itself is left alone
    older = {**saved, "sampler": {k: v for k, v in FLAT_SAMPLER.items() if k not in (
        "proposal", "strategy", "proposal_near_fraction", "near_gradient_distance")}}
    assert isinstance(upgraded(older, "unbounded").sampler, GridSamplerConfig)  # before proposals: the grid
    assert upgraded(older, "unbounded").regularize.near_gradient_distance == 0.0
    named = {**saved, "sampler": {**FLAT_SAMPLER, "strategy": "uniform"}}
    assert upgraded(named, "object").sampler.samples == 24 and upgraded(named, "object").sampler.render.samples == 16
    assert from_dict(NgpConfig, method.upgrade_saved_config(to_dict(NgpConfig()))) == NgpConfig()  # today's: as is
