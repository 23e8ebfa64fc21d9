"""`ngp bench ngp DATA`: speed of the reference and native paths on the same batch, peak memory,
and validation PSNR after fixed wall-clock budgets (optionally swept over T or encodings).

Everything is measured side by side in one process, so ratios are meaningful on a noisy machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path

import torch

from ngpkit.errors import NgpError


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmark a method: kernel paths, memory, PSNR vs time",
                              description="Benchmark Instant-NGP on a dataset: reference vs native step speed on "
                                          "the same batch, peak memory, and PSNR after fixed training budgets.")
    p.add_argument("method", choices=["ngp"], help="method to benchmark")
    p.add_argument("data", type=Path, help="dataset folder")
    p.add_argument("--minutes", default="1,2,5,10", help="comma-separated training budgets (minutes) for the curve")
    p.add_argument("--sweep", choices=["log2_T", "encoding"], help="rerun the curve for several values")
    p.add_argument("--values", help="sweep values, e.g. 14,16,19 or hash,dense,frequency")
    p.add_argument("--downscale", type=int, default=1)
    p.add_argument("--val-views", type=int, default=3, help="validation views per PSNR point")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions of each path")
    p.add_argument("--skip-reference", action="store_true", help="time only the native path")
    p.add_argument("--json", type=Path, help="write all figures here")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="model config override")
    p.set_defaults(func=run)


def _peak_rss_gb() -> float:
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


def psnr_curve(method, scene, model_config, budgets: list[float], val_views: int, run_dir: Path) -> list[dict]:
    """Train once, validating when the training clock passes each budget."""
    from ngpkit.train import TrainConfig, Trainer

    task = method.build(scene, model_config, torch.device("cpu"))
    task.val_indices = task.val_indices[:val_views]
    config = TrainConfig(**{**method.train_defaults, "steps": 10**7, "val_every": 0}, progress=False,
                         tensorboard=False, checkpoint_every=0)
    trainer = Trainer(task, config, run_dir)
    curve = []
    for minutes in budgets:
        config.max_minutes = minutes
        summary = trainer.fit()
        curve.append({"minutes": minutes, "step": summary["step"], "psnr": summary["psnr"]})
        print(f"  {minutes:5.1f} min: step {summary['step']:6d}  val PSNR {summary['psnr']:.2f}", flush=True)
    return curve, task


def run(args: argparse.Namespace) -> int:
    from ngpkit.commands.train import build_model_config, parse_overrides
    from ngpkit.data.normalize import apply_normalization
    from ngpkit.run import load_dataset
    from ngpkit.tasks import get_method

    method = get_method(args.method)
    budgets = sorted(float(v) for v in args.minutes.split(","))
    scene = load_dataset(args.data, args.downscale)
    scene = apply_normalization(scene, method.normalize(scene))
    overrides = parse_overrides(args.set)
    sweep_values: list = [None]
    if args.sweep:
        if not args.values:
            raise NgpError("--sweep needs --values")
        sweep_values = [int(v) if args.sweep == "log2_T" else v for v in args.values.split(",")]
    results = {"data": str(args.data), "threads": torch.get_num_threads(), "curves": []}
    task = None
    for value in sweep_values:
        values = dict(overrides)
        if value is not None:
            values[args.sweep] = value
        label = f"{args.sweep}={value}" if value is not None else "default"
        print(f"PSNR vs training time ({label}):", flush=True)
        model_config = build_model_config(method, None, [], values)
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            curve, task = psnr_curve(method, scene, model_config, budgets, args.val_views, Path(tmp))
        results["curves"].append({"setting": label, "curve": curve})
    # Kernel paths on the same batch, with the grid of the last trained model (realistic samples).
    n_rays = task.n_rays
    native = time_step(task, "native", n_rays, args.repeats)
    results["native"] = native
    print(f"native    : {native['samples_per_s']:,.0f} samples/s, {native['steps_per_s']:.2f} steps/s "
          f"({native['samples']} samples, {n_rays} rays per step)")
    if not args.skip_reference:
        reference = time_step(task, "torch", n_rays, max(1, args.repeats // 2))
        results["reference"] = reference
        results["native_over_reference"] = native["samples_per_s"] / reference["samples_per_s"]
        print(f"reference : {reference['samples_per_s']:,.0f} samples/s, {reference['steps_per_s']:.2f} steps/s")
        print(f"native / reference: {results['native_over_reference']:.1f}x")
    results["peak_rss_gb"] = _peak_rss_gb()
    print(f"peak memory (RSS): {results['peak_rss_gb']:.2f} GB")
    if args.json:
        from ngpkit.runio import write_json

        write_json(args.json, results)
    else:
        print(json.dumps(results, indent=2))
    return 0
