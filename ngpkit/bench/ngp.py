"""`ngp bench ngp DATA`: validation PSNR after fixed training budgets (minutes, or steps for the
per-step comparison with the paper's batch), rays per step and samples per ray, the speed of the
reference and native paths on the same batch, the time of a full-resolution frame, peak memory,
and with --profile where the time of a training step goes."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from ngpkit.memory import peak_rss_gb
from ngpkit.runs import start_session
from ngpkit.tasks import Method, build_config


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


def _last_train_record(run_dir: Path) -> dict:
    import json

    lines = [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in lines if r.get("kind") == "train"]
    return train[-1] if train else {}


def psnr_curve(method: Method, config: Any, budgets: list[float], run_dir: Path,
               by: str = "minutes") -> tuple[list[dict], Any]:
    """Train once, validating when the run clock (`ngpkit.clock`) passes each budget (minutes), or
    the step count each budget (steps)."""
    session = start_session(method, config, run_dir)
    trainer = session.trainer
    curve = []
    for budget in budgets:
        if by == "steps":
            trainer.config.steps, trainer.config.max_minutes = int(budget), None
        else:
            trainer.config.max_minutes = budget
        trainer.budget.max_minutes = trainer.config.max_minutes
        summary = trainer.fit()
        last = _last_train_record(run_dir)
        point = {by: budget, "step": summary["step"], "minutes": summary["train_seconds"] / 60.0,
                 "psnr": summary["psnr"], "split": summary.get("split"), "rays_per_step": last.get("rays"),
                 "samples_per_ray": last.get("samples_per_ray"), "marched_per_ray": last.get("marched_per_ray")}
        curve.append(point)
        print(f"  {budget:g} {by}: step {summary['step']:6d}, {point['minutes']:6.2f} min, val PSNR "
              f"{summary['psnr']:.2f} ({point['rays_per_step']} rays/step, "
              f"{point['samples_per_ray'] or 0:.1f} samples/ray shaded of {point['marched_per_ray'] or 0:.1f} marched)",
              flush=True)
    return curve, session


@torch.no_grad()
def frame_seconds(task, scene, repeats: int = 2) -> dict:
    """Median seconds to render the first held-out view at its full resolution."""
    from ngpkit.evaluation import held_out

    index = held_out(scene).indices[0]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        task.render_view(scene, index)
        times.append(time.perf_counter() - t0)
    w, h = int(scene.cameras.width[index]), int(scene.cameras.height[index])
    return {"width": w, "height": h, "seconds": statistics.median(times)}


def bench_ngp(method: Method, data: Path, budgets: list[float], overrides: dict, sweep: str | None = None,
              values: list | None = None, val_views: int = 3, repeats: int = 3, skip_reference: bool = False,
              by: str = "minutes", profile: bool = False) -> dict:
    """The whole benchmark; prints as it goes and returns every figure."""
    results: dict = {"data": str(data), "threads": torch.get_num_threads(), "by": by, "curves": []}
    session = None
    for value in values or [None]:
        settings = {"data.path": str(Path(data).resolve()), "loop.steps": 10**7, "loop.val_every": 0,
                    "loop.val_views": val_views, "loop.progress": False, "loop.tensorboard": False,
                    "loop.checkpoint_every": 0, **overrides}
        if value is not None:
            settings[sweep] = value
        label = f"{sweep}={value}" if value is not None else "default"
        print(f"PSNR vs training {'time' if by == 'minutes' else 'steps'} ({label}):", flush=True)
        config = build_config(method, overrides=settings)
        with tempfile.TemporaryDirectory() as tmp:
            curve, session = psnr_curve(method, config, budgets, Path(tmp), by)
        results["curves"].append({"setting": label, "curve": curve})
    task = session.task
    frame = frame_seconds(task, session.scene)
    results["frame"] = frame
    print(f"render    : a {frame['width']}x{frame['height']} frame in {frame['seconds']:.2f} s", flush=True)
    if profile:
        from ngpkit.bench.profile import format_profile, profile_steps

        results["profile"] = profile_steps(task, session.trainer.optimizer, session.trainer.step)
        print(format_profile(results["profile"]), flush=True)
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
