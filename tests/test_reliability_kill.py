"""`ngp train` killed from outside, in subprocesses on a tiny synthetic scene: Ctrl-C and SIGTERM
save and exit 130; kill -9 loses at most `checkpoint_minutes` of training; resuming continues
from the checkpoint, removes a killed save's temporary and cuts metrics.jsonl back, so every step
is logged exactly once."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from polling import until
from tiny_run import TINY_NERF

from ngpkit.data.synthetic import generate
from ngpkit.runio import CHECKPOINT


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("kill") / "scene", res=16, views=8)


def ngp(*args: str) -> list[str]:
    return [sys.executable, "-m", "ngpkit.cli", *args]


def train_args(scene: Path, run: Path, steps: int, checkpoint_minutes: float = 0.0) -> list[str]:
    sets = [x for k, v in TINY_NERF.items() for x in ("--set", f"{k}={v}")]
    return ngp("train", str(scene), "--method", "nerf", "--out", str(run), "--steps", str(steps), "--no-progress",
               "--set", "tensorboard=false", "--set", "val_every=0", "--set", "log_every=1",
               "--set", "checkpoint_every=0", "--set", f"checkpoint_minutes={checkpoint_minutes}", *sets)


def records(run: Path) -> list[dict]:
    """The complete train records of metrics.jsonl (a line being written is skipped)."""
    out = []
    path = run / "metrics.jsonl"
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if record.get("kind") == "train":
                out.append(record)
    return out


def wait_until(condition, proc: subprocess.Popen, timeout: float = 240.0) -> None:
    until(condition, timeout, "the training's records", process=proc)


def checkpoint(run: Path) -> dict:
    return torch.load(run / CHECKPOINT, weights_only=True)


def stop_with(proc: subprocess.Popen, signum: int) -> tuple[int, str, str]:
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def test_ctrl_c_and_sigterm_save_and_exit_130_and_resume_logs_every_step_once(scene, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(train_args(scene, run, 10**6), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: len(records(run)) >= 20, proc)
    code, out, err = stop_with(proc, signal.SIGINT)
    first = checkpoint(run)["step"]
    assert code == 130 and f"Ctrl-C: stopped at step {first}; checkpoint saved" in out, (out, err)
    assert first >= 20 and "Traceback" not in err

    proc = subprocess.Popen(ngp("train", "--resume", str(run), "--steps", str(10**6), "--no-progress"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: records(run)[-1]["step"] >= first + 20, proc)
    code, out, err = stop_with(proc, signal.SIGTERM)  # a cluster's time limit
    second = checkpoint(run)["step"]
    assert code == 130 and f"SIGTERM: stopped at step {second}; checkpoint saved" in out, (out, err)
    assert second >= first + 20

    done = subprocess.run(ngp("train", "--resume", str(run), "--steps", str(second + 5), "--no-progress"),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and f"done: step={second + 5}" in done.stdout, done.stderr
    assert [r["step"] for r in records(run)] == list(range(1, second + 6))  # each step once


def test_kill_9_loses_at_most_checkpoint_minutes_of_training(scene, tmp_path):
    run = tmp_path / "run"
    minutes = 0.01  # 0.6 s
    proc = subprocess.Popen(train_args(scene, run, 10**6, minutes), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    wait_until(lambda: (run / CHECKPOINT).is_file() and len(records(run)) > 0
               and records(run)[-1]["train_seconds"] > 3.0, proc)
    proc.kill()  # SIGKILL: no handler runs
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    saved = checkpoint(run)
    logged = records(run)[-1]
    step_seconds = max(b["train_seconds"] - a["train_seconds"] for a, b in zip(records(run), records(run)[1:]))
    lost = logged["train_seconds"] - saved["train_seconds"]
    # The kill may fall between a save and that step's log line: the checkpoint is then at most a
    # step ahead of the log (nothing lost). Otherwise at most the interval, a step and a save are lost.
    assert -(step_seconds + 0.5) <= lost <= minutes * 60 + 2 * step_seconds + 0.5, (lost, step_seconds)
    assert saved["step"] <= logged["step"] + 1

    stale = run / ".checkpoint.pt.x8k2qv.tmp"  # what a kill during a save leaves
    stale.write_bytes(b"\0" * 4096)
    resumed = subprocess.run(ngp("train", "--resume", str(run), "--steps", str(saved["step"] + 3), "--no-progress"),
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert not stale.exists() and stale.name in resumed.stdout
    if logged["step"] > saved["step"]:
        assert f"dropped {logged['step'] - saved['step']} record(s)" in resumed.stdout
    assert [r["step"] for r in records(run)] == list(range(1, saved["step"] + 4))
