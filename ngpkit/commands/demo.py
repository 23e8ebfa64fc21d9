"""`ngp demo`: the whole pipeline in a few minutes on a laptop CPU, with no arguments.

Generates a synthetic scene with exact ground truth, trains Instant-NGP on it for a fixed wall-clock
budget, renders novel views and prints the validation PSNR.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="synthesise a scene, train Instant-NGP on it, render novel views",
                              description="End-to-end demo: synthetic scene -> Instant-NGP -> novel views and PSNR.")
    p.add_argument("--out", type=Path, default=Path("ngp-demo"), help="folder for the scene and the run")
    p.add_argument("--minutes", type=float, default=2.8, help="total wall-clock budget, including kernel builds")
    p.add_argument("--res", type=int, default=80, help="image resolution of the synthetic scene")
    p.add_argument("--views", type=int, default=60, help="number of synthetic views")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.data import load_scene
    from ngpkit.data.normalize import apply_normalization
    from ngpkit.data.synthetic import generate
    from ngpkit.imsave import save_png
    from ngpkit.run import RunInfo, write_run_config
    from ngpkit.tasks import get_method
    from ngpkit.train import TrainConfig, Trainer

    start = time.perf_counter()
    data_dir = args.out / "scene"
    if not (data_dir / "transforms_train.json").is_file():
        print(f"generating a {args.res}x{args.res} synthetic scene with {args.views} views in {data_dir} ...")
        generate(data_dir, res=args.res, views=args.views, seed=0)
    method = get_method("ngp")
    scene = load_scene(data_dir)
    model_config = method.config_cls(**{**method.presets["cpu"], "log2_T": 17, "n_max": 512,
                                        "target_samples": 2**15})
    norm = method.normalize(scene)
    scene = apply_normalization(scene, norm)
    # Build the native kernels before the clock for training starts (a no-op once cached).
    task = method.build(scene, model_config, torch.device("cpu"))
    task.train_step(0, torch.Generator().manual_seed(0))
    task = method.build(scene, model_config, torch.device("cpu"))
    render_budget = 15.0
    minutes = max((args.minutes * 60.0 - (time.perf_counter() - start) - render_budget) / 60.0, 0.25)
    train_config = TrainConfig(**{**method.train_defaults, "steps": 100000, "val_every": 0}, max_minutes=minutes,
                               progress=not args.no_progress, tensorboard=False)
    run_dir = args.out / "run"
    write_run_config(run_dir, RunInfo(method, model_config, train_config, data_dir.resolve(), 1, norm))
    print(f"training Instant-NGP for {minutes * 60:.0f} s ...")
    summary = Trainer(task, train_config, run_dir).fit()
    test = [int(i) for i in scene.splits.get("test", scene.splits["val"])[:4]]
    psnrs = []
    for index in test:
        out = task.render_view(scene, index)
        gt = scene.image_float(index, task.background())
        psnrs.append(float(-10 * np.log10(np.mean((out["rgb"] - gt) ** 2))))
        save_png(run_dir / "novel_views" / f"{Path(scene.names[index]).name}.png", np.concatenate([out["rgb"], gt], 1))
    elapsed = time.perf_counter() - start
    print(f"validation PSNR {summary.get('psnr', float('nan')):.2f} dB after {summary.get('step', 0)} steps; "
          f"novel-view (test) PSNR {np.mean(psnrs):.2f} dB over {len(test)} views")
    print(f"renders: {run_dir / 'novel_views'}   total time {elapsed:.0f} s")
    from ngpkit.report import write_report

    print(f"report: {write_report(run_dir)}")
    return 0
