"""Run reports (report.md / report.json / plots), the hook in `ngp train`, and `ngp runs`."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image
from tiny_run import TINY_NERF, make_tiny_run

from ngpkit.cli import main
from ngpkit.commands.runs import find_runs, run_rows
from ngpkit.report import write_report


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("report"))


def png_size(path) -> tuple[int, int]:
    with Image.open(path) as img:
        img.verify()
    return Image.open(path).size


def test_report_holds_config_metrics_protocol_and_plots(run_dir):
    md_path = write_report(run_dir)
    assert md_path == run_dir / "report.md"
    report = json.loads((run_dir / "report.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    assert report["method"] == "nerf" and report["steps"] == metrics["final"]["step"] == 30
    assert report["final"]["psnr"] == metrics["final"]["psnr"]
    assert report["train_seconds"] == metrics["final"]["train_seconds"]
    assert report["config"] == config["config"]  # the whole config tree
    assert report["dataset"]["path"] == config["config"]["data"]["path"]
    assert report["final"]["split"] == "val"  # the synthetic scene has a val split
    assert [h["step"] for h in report["history"]] == [15, 30]
    for key in ("psnr_vs_time", "loss", "val_grid"):
        w, h = png_size(run_dir / report["plots"][key])
        assert w > 100 and h > 100
    md = md_path.read_text()
    assert f"{metrics['final']['psnr']:.4g}" in md
    assert "11x11 Gaussian window, sigma = 1.5, K = (0.01, 0.03)" in md and "LPIPS" in md and "white" in md
    for key in ("psnr_vs_time", "loss", "val_grid"):
        assert f"]({report['plots'][key]})" in md
    assert '"n_coarse": 8' in md  # the config is in the report
    assert report["val_renders"].startswith("the Trainer's")
    assert report["val_render_labels"] == ["r_0, step 15", "r_0, step 30"]


def test_report_renders_fresh_views_and_includes_eval_results(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    assert main(["eval", str(copy), "--split", "test", "--no-lpips"]) == 0
    write_report(copy, render_views=2)
    report = json.loads((copy / "report.json").read_text())
    evaluated = json.loads((copy / "eval_test" / "metrics.json").read_text())["mean"]
    assert report["evaluations"]["test"]["mean"]["ssim"] == evaluated["ssim"]
    assert report["val_renders"] == "validation views rendered for this report"
    assert report["val_render_labels"] == ["val/r_0"]  # the scene has one val view
    grid = np.asarray(Image.open(copy / "report" / "val_grid.png"))
    assert grid.shape[1] == 2 * grid.shape[0]  # one row: render | ground truth
    md = (copy / "report.md").read_text()
    assert "## Evaluation (`ngp eval`)" in md and f"{evaluated['ssim']:.4g}" in md


def test_report_without_val_images_or_data_notes_it(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    shutil.rmtree(copy / "val")
    config = json.loads((copy / "config.json").read_text())
    config["config"]["data"]["path"] = str(tmp_path / "moved-away")
    (copy / "config.json").write_text(json.dumps(config))
    write_report(copy)
    report = json.loads((copy / "report.json").read_text())
    assert "val_grid" not in report["plots"] and report["val_renders"] is None
    assert any("validation renders unavailable" in n for n in report["notes"])
    assert "validation renders unavailable" in (copy / "report.md").read_text()
    assert (copy / "report" / "psnr_vs_time.png").is_file()


def test_ngp_train_writes_the_report(run_dir, tmp_path):
    data = run_dir.parent / "scene"
    out = tmp_path / "trained"
    sets = []
    for key, value in TINY_NERF.items():
        sets += ["--set", f"{key}={value}"]
    assert main(["train", str(data), "--method", "nerf", *sets, "--steps", "4", "--out", str(out),
                 "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["steps"] == 4 and (out / "report.md").is_file()


def test_ngp_runs_lists_runs_with_metrics(run_dir, tmp_path, capsys):
    root = tmp_path / "runs"
    shutil.copytree(run_dir, root / "done")
    shutil.copytree(run_dir, root / "group" / "unfinished")
    (root / "group" / "unfinished" / "metrics.json").unlink()
    (root / "not-a-run").mkdir()
    assert find_runs(root) == [root / "done", root / "group" / "unfinished"]
    rows = {r["name"]: r for r in run_rows(root)}
    psnr = json.loads((run_dir / "metrics.json").read_text())["final"]["psnr"]
    assert rows["done"]["psnr"] == psnr and rows["done"]["steps"] == 30 and rows["done"]["finished"]
    assert not rows["group/unfinished"]["finished"]
    assert rows["group/unfinished"]["psnr"] == psnr  # the last logged validation
    assert main(["runs", str(root)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:6] == ["run", "method", "data", "steps", "minutes", "val"]
    done = next(line for line in table if line.startswith("done"))
    assert "nerf" in done and "scene" in done and f"{psnr:.2f}" in done and " val " in done
    assert any(line.startswith("group/unfinished") and "30*" in line for line in table)
    assert main(["runs", str(root), "--json"]) == 0
    assert {r["name"] for r in json.loads(capsys.readouterr().out)} == {"done", "group/unfinished"}
    assert main(["runs", str(tmp_path / "nowhere")]) == 2
