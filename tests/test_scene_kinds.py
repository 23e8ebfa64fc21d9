"""Instant-NGP end to end on real-capture layouts: small synthetic scenes (`ngp data synth --layout
forward-facing` and `--layout 360`, the subject before a far textured sky) are detected by kind,
trained for a fixed number of steps and scored on their held-out views. Each PSNR floor sits below
what that kind's bounding and sampling (proposal networks, the default for real captures) reach and
above what the same training reaches with the scene forced to another kind, so wrong bounding or
sampling fails. A 360 capture needs many views
(each part of its sky is seen by a few of them) and enough pixels that the subject's resolution
shows: 64 views of 48 px (at 32 px the subject's cube alone gained 0.8 dB over a forced object;
with 24 views of 40 px every bounding stayed at 12-17 dB)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import ngpkit
from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate

STEPS = 600
SMALL = {"model.n_levels": 8, "model.log2_T": 14, "model.n_max": 256, "rays.target_samples": 1 << 13,
         "loop.val_views": 1, "loop.tensorboard": False}

# test views; measured 29.33 dB; forced object 19.69; occupancy marching (sampler:grid) 23.21;
# rays.ndc (with proposals, another valid bounding of the kind) 28.29
PSNR_FLOOR = 27.0
MOST_SAMPLES = 40  # the radiance field's samples per ray (the target for real captures; measured 32)


def train_and_score(data: Path, run: Path, steps: int = STEPS, extra: tuple[str, ...] = (),
                    views: int = 16) -> tuple[float, float]:
    """Train Instant-NGP on `data` through the CLI; (test-view PSNR, the radiance field's samples
    per ray in the last logged step)."""
    sets = [f"--set={key}={json.dumps(value)}" for key, value in SMALL.items()]
    assert ngp(["train", str(data), "--method", "ngp", *sets, *extra, "--steps", str(steps), "--val-every", "0",
                "--no-progress", "--out", str(run)]) == 0
    result = ngpkit.evaluate(run, split="test", with_lpips=False)
    assert result["split"] == "test" and len(result["views"]) == len(range(0, views, 8))  # views 0, 8, ... (LLFF)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in records if "samples_per_ray" in r][-1]
    assert last["step"] >= steps - 25
    return float(result["mean"]["psnr"]), float(last["samples_per_ray"])


@pytest.mark.slow
def test_forward_facing_is_detected_bounded_and_learned(tmp_path, capsys):
    data = generate(tmp_path / "scene", res=40, views=16, layout="forward-facing")
    assert ngp(["data", "info", str(data), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "forward-facing"
    psnr, samples = train_and_score(data, tmp_path / "run")
    assert psnr >= PSNR_FLOOR, f"test PSNR {psnr:.2f} dB below the floor {PSNR_FLOOR}"
    assert samples <= MOST_SAMPLES, f"{samples:.1f} samples per ray"



# test views; measured 26.36 dB (26.06 with disparity spacing); forced object 17.05; forced forward-facing
# 23.48; occupancy marching 21.09
PSNR_FLOOR_360 = 24.5
STEPS_360 = 1000


@pytest.mark.slow
def test_360_capture_is_detected_unbounded_and_learned(tmp_path, capsys):
    data = generate(tmp_path / "scene", res=48, views=64, layout="360")
    assert ngp(["data", "info", str(data), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "unbounded"
    psnr, samples = train_and_score(data, tmp_path / "run", steps=STEPS_360, views=64)
    task = ngpkit.open_run(tmp_path / "run", images=False).task
    assert task.n_cascades > 1  # the sky lies beyond the subject's cube: cascades reach it
    assert task.field.domain_scale == 2 ** (task.n_cascades - 1)  # and the field spans them
    assert psnr >= PSNR_FLOOR_360, f"test PSNR {psnr:.2f} dB below the floor {PSNR_FLOOR_360}"
    assert samples <= MOST_SAMPLES, f"{samples:.1f} samples per ray"
