"""`ngp bench ngp DATA`: speed of the reference and native paths on the same batch, peak memory,
and validation PSNR after fixed training budgets (optionally swept over a config field)."""

from __future__ import annotations

import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from ngpkit.runs import start_session
from ngpkit.tasks import Method, build_config


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def time_step(task, backend: str, n_rays: int, repeats: int) -> dict:
    """Median seconds of one training step (forward + backward) on a fixed batch with `backend`."""
    from ngpkit.ops import set_backend

    set_backend(backend)
    times, samples = [], 0
    for i in range(repeats + 1):  # the first call warms up (builds kernels, faults in memory)
        task.n_rays = n_rays
        generator = torch.Generator().manual_seed(1234)
        t0 = time.perf_counter()
        out = task.train_step(10**6, generator)
        out.loss.backward()
        elapsed = time.perf_counter() - t0
        samples = out.samples
        for p in task.field.parameters():
            p.grad = None
        if i:
            times.append(elapsed)
    set_backend("auto")
    seconds = statistics.median(times)
    return {"backend": backend, "step_seconds": seconds, "steps_per_s": 1.0 / seconds,
            "samples": samples, "samples_per_s": samples / seconds, "rays": n_rays}


def psnr_curve(method: Method, config: Any, budgets: list[float], run_dir: Path) -> tuple[list[dict], Any]:
    """Train once, validating when the training clock passes each budget (minutes)."""
    session = start_session(method, config, run_dir)
    trainer = session.trainer
    curve = []
    for minutes in budgets:
        trainer.config.max_minutes = minutes
        summary = trainer.fit()
        curve.append({"minutes": minutes, "step": summary["step"], "psnr": summary["psnr"],
                      "split": summary.get("split")})
        print(f"  {minutes:5.1f} min: step {summary['step']:6d}  val PSNR {summary['psnr']:.2f}", flush=True)
    return curve, session.task


def bench_ngp(method: Method, data: Path, budgets: list[float], overrides: dict, sweep: str | None = None,
              values: list | None = None, val_views: int = 3, repeats: int = 3, skip_reference: bool = False) -> dict:
    """The whole benchmark; prints as it goes and returns every figure."""
    results: dict = {"data": str(data), "threads": torch.get_num_threads(), "curves": []}
    task = None
    for value in values or [None]:
        settings = {"data.path": str(Path(data).resolve()), "loop.steps": 10**7, "loop.val_every": 0,
                    "loop.val_views": val_views, "loop.progress": False, "loop.tensorboard": False,
                    "loop.checkpoint_every": 0, **overrides}
        if value is not None:
            settings[sweep] = value
        label = f"{sweep}={value}" if value is not None else "default"
        print(f"PSNR vs training time ({label}):", flush=True)
        config = build_config(method, overrides=settings)
        with tempfile.TemporaryDirectory() as tmp:
            curve, task = psnr_curve(method, config, budgets, Path(tmp))
        results["curves"].append({"setting": label, "curve": curve})
    # Kernel paths on the same batch, with the grid of the last trained model (realistic samples).
    n_rays = task.n_rays
    native = time_step(task, "native", n_rays, repeats)
    results["native"] = native
    print(f"native    : {native['samples_per_s']:,.0f} samples/s, {native['steps_per_s']:.2f} steps/s "
          f"({native['samples']} samples, {n_rays} rays per step)")
    if not skip_reference:
        reference = time_step(task, "torch", n_rays, max(1, repeats // 2))
        results["reference"] = reference
        results["native_over_reference"] = native["samples_per_s"] / reference["samples_per_s"]
        print(f"reference : {reference['samples_per_s']:,.0f} samples/s, {reference['steps_per_s']:.2f} steps/s")
        print(f"native / reference: {results['native_over_reference']:.1f}x")
    results["peak_rss_gb"] = peak_rss_gb()
    print(f"peak memory (RSS): {results['peak_rss_gb']:.2f} GB")
    return results
