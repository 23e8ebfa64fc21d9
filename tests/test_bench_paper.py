"""`ngp bench paper CLAIM` end to end on tiny generated data: each claim writes its table (the
paper's column exactly as published, ours beside it), its results and its plot; a second
invocation runs no cell again, and a cell whose result is missing (an interrupted one) is the
only one run again; progress is plain lines off a terminal; options a claim would ignore and bad
values are one-line errors. Cells run in this process here (the child-process boundary is
exercised by the time table's test), so each claim takes seconds."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_bench_paper_values import NERF_TABLE2, NGP_FIGURE6

from ngpkit.bench.paper import cells as cells_module
from ngpkit.bench.paper import child
from ngpkit.cli import main as ngp


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    """A tiny Blender scene, a textured image and a mesh."""
    import trimesh

    from ngpkit.data.synthetic import generate

    root = tmp_path_factory.mktemp("paper-data")
    scene = generate(root / "scene", res=16, views=10)
    y, x = np.mgrid[0:48, 0:48].astype(np.float32)
    rgb = np.stack([np.sin(x / 3.0), np.cos(y / 4.0), np.sin((x + y) / 5.0)], -1) * 0.5 + 0.5
    Image.fromarray((rgb * 255).astype(np.uint8)).save(root / "image.png")
    trimesh.creation.icosphere(subdivisions=2).export(root / "mesh.obj")
    return {"scene": scene, "image": root / "image.png", "mesh": root / "mesh.obj"}


class InProcess:
    """Runs cells in this process (as the child would) and counts them."""

    def __init__(self) -> None:
        self.ran: list[str] = []

    def __call__(self, cell, run_dir: Path, log: Path) -> dict:
        self.ran.append(cell.name)
        return child.run_cell({**asdict(cell), "run_dir": str(run_dir)})


@pytest.fixture
def in_process(monkeypatch) -> InProcess:
    runner = InProcess()
    monkeypatch.setattr(cells_module, "run_child", runner)
    return runner


def table_rows(markdown: str) -> list[list[str]]:
    """The body rows of every markdown table in `markdown`, cells stripped."""
    rows = []
    for line in markdown.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def run_claim(capsys, *argv: str) -> tuple[int, str, str]:
    code = ngp(["bench", "paper", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_nerf_ablations_table_rho_and_resume(data, tmp_path, in_process, capsys):
    out = tmp_path / "out"
    argv = ["nerf-ablations", "--scene", str(data["scene"]), "--max-minutes", "0.01", "--downscale", "1",
            "--eval-every", "2", "--val-views", "1", "--no-lpips", "--out", str(out)]
    code, stdout, stderr = run_claim(capsys, *argv)
    assert code == 0, stderr
    assert len(in_process.ran) == 9 and in_process.ran[-1] == "complete"
    markdown = (out / "nerf-ablations.md").read_text()
    rows = table_rows(markdown)
    header, body = rows[0], rows[1:]
    assert len(body) == 9 and header[7:9] == ["PSNR paper", "PSNR ours"]
    assert [(r[1], float(r[7]), float(r[9]), float(r[11])) for r in body] == NERF_TABLE2
    assert all(float(r[8]) > 0 for r in body)
    assert [r[3] for r in body] == ["—", "—", "8", "8", "8", "8", "5", "15", "8"]  # L of cpu-small's rows
    assert body[0][4] == body[3][4] == "(64, -)"  # 16 + 16 + 32 queries as coarse samples
    results = json.loads((out / "nerf-ablations.json").read_text())
    assert -1.0 <= results["against_mean"]["rho"] <= 1.0 and "Spearman's rho" in markdown
    assert results["against_scene"] == {}  # "scene" is not one of the paper's scenes
    assert (out / "nerf-ablations.png").stat().st_size > 0
    assert "\r" not in stderr and "[9/9] 9) Complete Model" in stderr and "overall: 9/9 cells done" in stderr

    in_process.ran.clear()
    stored = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    code, _, stderr = run_claim(capsys, *argv)
    assert code == 0 and in_process.ran == [], "a second invocation reruns nothing"
    assert "9 finished earlier" in stderr and "0 to run" in stderr
    assert {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")} == stored

    interrupted = next((out / "cells").glob("nerf-ablations-L5-*.json"))
    interrupted.unlink()  # as an interrupted cell leaves it: no result
    (out / "runs" / interrupted.stem).mkdir(parents=True)  # and its half-trained run
    code, _, stderr = run_claim(capsys, *argv)
    assert code == 0 and in_process.ran == ["L5"] and "1 to run" in stderr
    assert not (out / "runs" / interrupted.stem).exists()

    in_process.ran.clear()
    code, _, _ = run_claim(capsys, *argv[:4], "0.02", *argv[5:])
    assert code == 0 and len(in_process.ran) == 9, "another budget is another config: every cell runs"


def test_nerf_ablations_on_a_paper_scene_add_its_column():
    from ngpkit.bench.paper.nerf_ablations import AblationSettings, ablation_cells, ablation_markdown, ablation_summary

    settings = AblationSettings(Path("somewhere/lego"))
    cells = ablation_cells(settings)
    ours = [20.0, 21.0, 24.0, 25.0, 23.0, 24.5, 26.0, 22.0, 24.6]  # made up
    results = [{"steps": 100, "train_seconds": 60.0, "train_views": 100,
                "eval": {"psnr": p, "ssim": 0.9, "lpips": 0.1, "views": 25, "label": "val"}} for p in ours]
    summary = ablation_summary(settings, cells, results)
    rows = table_rows(ablation_markdown(summary))
    header, body = rows[0], rows[1:]
    assert header[7:10] == ["PSNR paper", "PSNR paper, lego", "PSNR ours"]
    assert [float(r[8]) for r in body] == [26.38, 27.75, 29.93, 31.42, 27.97, 31.53, 30.77, 32.50, 32.54]
    assert [float(r[9]) for r in body] == ours
    from ngpkit.bench.paper.stats import spearman

    assert summary["against_scene"]["rho"] == pytest.approx(spearman([float(r[8]) for r in body], ours))
    assert {"paper_higher": "complete", "paper_lower": "L5"} in summary["against_scene"]["swapped_pairs"]


def test_time_table_speedup_in_child_processes(data, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["ngp-time-table", "--scene", str(data["scene"]), "--train-minutes", "0.005,0.01,0.02,0.03,0.05",
            "--downscale", "1", "--val-views", "1", "--eval-every", "5", "--out", str(out)]
    code, stdout, stderr = run_claim(capsys, *argv)
    assert code == 0, stderr
    markdown = (out / "ngp-time-table.md").read_text()
    body = table_rows(markdown)[1:]
    assert [r[0] for r in body] == ["1 s", "5 s", "15 s", "1 min", "5 min"]
    assert [r[2] for r in body] == ["—"] * 5  # "scene" is not one of the paper's scenes
    assert "Speed-up of hash over frequency at equal PSNR" in markdown
    results = json.loads((out / "ngp-time-table.json").read_text())
    scene = results["scenes"][0]
    runs = scene["runs"]
    # each rung is validated where the segment of steps that passes it ends (`train_ladder`): the hash grid's
    # short steps meet the rungs one by one, while one step of the 7 x 256 frequency MLP can pass several on a
    # slow machine; the speed-up reads only its last point
    assert len(runs["hash"]["curve"]) >= 3 and len(runs["frequency"]["curve"]) >= 1
    for method in ("hash", "frequency"):
        seconds = [point[0] for point in runs[method]["curve"]]
        assert seconds == sorted(set(seconds)), (method, seconds)
    assert runs["frequency"]["param_count"] > runs["hash"]["param_count"] / 100  # the 7 x 256 MLP
    assert scene["speedup"]["target_psnr"] == runs["frequency"]["curve"][-1][1]
    assert "\r" not in stderr and "overall: 2/2 cells done" in stderr
    code, _, stderr = run_claim(capsys, *argv)
    assert code == 0 and "2 finished earlier" in stderr and "0 to run" in stderr


def test_time_table_paper_column_on_a_paper_scene(tmp_path, data, in_process, capsys):
    lego = tmp_path / "lego"
    lego.symlink_to(data["scene"], target_is_directory=True)
    code, _, stderr = run_claim(capsys, "ngp-time-table", "--scene", str(lego), "--train-minutes",
                                "0.002,0.003,0.004,0.005,0.006", "--downscale", "1", "--val-views", "1",
                                "--eval-every", "5", "--out", str(tmp_path / "out"))
    assert code == 0, stderr
    body = table_rows((tmp_path / "out" / "ngp-time-table.md").read_text())[1:]
    assert [float(r[2]) for r in body] == [18.83, 30.13, 33.68, 35.63, 36.39]
    assert [r[4] for r in body] == ["—", "—", "—", "28.88", "32.77"]


def test_table_size_three_tasks(data, tmp_path, in_process, capsys):
    out = tmp_path / "out"
    argv = ["ngp-table-size", "--image", str(data["image"]), "--mesh", str(data["mesh"]), "--scene",
            str(data["scene"]), "--log2-T", "10,12", "--max-minutes", "0.01", "--downscale", "1", "--val-views", "1",
            "--eval-every", "5", "--out", str(out)]
    code, _, stderr = run_claim(capsys, *argv)
    assert code == 0, stderr
    assert in_process.ran == ["image-T10", "image-T12", "sdf-T10", "sdf-T12", "nerf-T10", "nerf-T12"]
    markdown = (out / "ngp-table-size.md").read_text()
    rows = table_rows(markdown)
    assert [r[0] for r in rows if r[0].startswith("2^")] == ["2^10", "2^12"] * 3
    results = json.loads((out / "ngp-table-size.json").read_text())
    for task in results["tasks"]:
        small, large = task["rows"]
        assert large["param_bytes"] > small["param_bytes"] > 0 and small["peak_rss_gb"] > 0
        assert small["metric"] is not None and task["rises_up_to_log2_T"] in (10, 12)
    in_process.ran.clear()
    code, _, stderr = run_claim(capsys, *argv)
    assert code == 0 and in_process.ran == [] and "6 finished earlier" in stderr


def test_gigapixel_figure6(tmp_path, in_process, capsys):
    out = tmp_path / "out"
    code, _, stderr = run_claim(capsys, "gigapixel", "--size", "64", "--max-minutes", "0.01", "--crops", "4",
                                "--out", str(out))
    assert code == 0, stderr
    assert (out / "gigapixel-data" / "texture_64.tif").is_file()
    body = table_rows((out / "gigapixel.md").read_text())[1:]
    assert [r[0] for r in body] == ["2^12", "2^17", "2^22"]
    assert [r[1] for r in body] == ["117 k", "2.7 M", "47.5 M"]
    assert [r[4] for r in body] == ["—", "—", "29.8"]
    results = json.loads((out / "gigapixel.json").read_text())
    assert [(r["log2_T"], r["paper_params"], r["paper_psnr"]) for r in results["rows"]] == NGP_FIGURE6
    assert all(r["psnr"] is not None and r["params"] > 0 for r in results["rows"])
    in_process.ran.clear()
    code, _, stderr = run_claim(capsys, "gigapixel", "--size", "64", "--max-minutes", "0.01", "--crops", "4",
                                "--out", str(out))
    assert code == 0 and in_process.ran == [] and "3 finished earlier" in stderr


@pytest.mark.parametrize("argv, message", [
    (["nerf-ablations", "--scene", "no/such/scene"], "--scene no/such/scene: no such folder"),
    (["nerf-ablations", "--scene", "{scene}", "--max-minutes", "0"], "--max-minutes must be positive"),
    (["ngp-time-table", "--scene", "{scene}", "--train-minutes", "1,2,3"], "give 5 rising training times"),
    (["ngp-table-size", "--log2-T", "14"], "give the data of at least one task"),
    (["ngp-table-size", "--image", "{image}", "--downscale", "2"], "--downscale: these set the NeRF task"),
    (["ngp-table-size", "--image", "{image}", "--log2-T", "14,x"], "--log2-T expects comma-separated integers"),
    (["ngp-table-size", "--image", "{image}", "--log2-T", "40"], "--log2-T 40: a hash-table size must be"),
    (["gigapixel", "--image", "{image}", "--size", "100"], "--size: --size sizes the generated image"),
    (["nerf-ablations", "--scene", "{scene}", "--preset", "huge"], "has no preset 'huge'"),
])
def test_bad_options_are_one_line(data, tmp_path, capsys, argv, message):
    argv = [a.format(scene=data["scene"], image=data["image"]) for a in argv] + ["--out", str(tmp_path / "out")]
    code, _, stderr = run_claim(capsys, *argv)
    assert code == 2 and message in stderr and len(stderr.strip().splitlines()) == 1, stderr
    assert "Traceback" not in stderr
