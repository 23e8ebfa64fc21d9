"""Instant-NGP end to end on a forward-facing capture: a small synthetic scene (`ngp data synth
--layout forward-facing`, the subject before a far textured sky) is detected as forward-facing,
trained for a fixed number of steps and scored on its held-out views. The PSNR floor sits below
what the forward-facing bounding and marching reach and above what the same training reaches
with the scene forced to `object`, which also marches more samples per ray, so wrong bounding or
marching fails. The 360° layout is not here: at a CI-sized scene and budget its held-out PSNR
(about 12-13 dB) is within 1.3-1.8 dB of the forced-object run, too close for a floor."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import ngpkit
from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate

STEPS = 600
SMALL = {"model.n_levels": 8, "model.log2_T": 14, "model.n_max": 256, "sampler.target_samples": 1 << 13,
         "sampler.grid_resolution": 64, "loop.val_views": 1, "loop.tensorboard": False}

PSNR_FLOOR = 20.5  # test views; measured 22.66 dB; forced object: 16.62 dB; sampler.ndc: 19.50 dB
MOST_MARCHED = 290  # samples marched per ray in the last logged step; measured 237; forced object: 331


def train_and_score(data: Path, run: Path, steps: int = STEPS, extra: tuple[str, ...] = (),
                    views: int = 16) -> tuple[float, float]:
    """Train Instant-NGP on `data` through the CLI; (test-view PSNR, marched samples per ray in the
    last logged step)."""
    sets = [f"--set={key}={json.dumps(value)}" for key, value in SMALL.items()]
    assert ngp(["train", str(data), "--method", "ngp", *sets, *extra, "--steps", str(steps), "--val-every", "0",
                "--no-progress", "--out", str(run)]) == 0
    result = ngpkit.evaluate(run, split="test", with_lpips=False)
    assert result["split"] == "test" and len(result["views"]) == len(range(0, views, 8))  # views 0, 8, ... (LLFF)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in records if "marched_per_ray" in r][-1]
    assert last["step"] >= steps - 25
    return float(result["mean"]["psnr"]), float(last["marched_per_ray"])


@pytest.mark.slow
def test_forward_facing_is_detected_bounded_and_learned(tmp_path, capsys):
    data = generate(tmp_path / "scene", res=40, views=16, layout="forward-facing")
    assert ngp(["data", "info", str(data), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "forward-facing"
    psnr, marched = train_and_score(data, tmp_path / "run")
    assert psnr >= PSNR_FLOOR, f"test PSNR {psnr:.2f} dB below the floor {PSNR_FLOOR}"
    assert marched <= MOST_MARCHED, f"{marched:.1f} samples marched per ray"

