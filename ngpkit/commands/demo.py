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
    p.add_argument("--out", type=Path, default=Path("ngp-demo"),
                   help="folder for the synthetic scene (OUT/scene) and the run (OUT/run) (default ngp-demo)")
    p.add_argument("--max-minutes", type=float, default=2.8,
                   help="wall-clock budget of the whole demo, a kernel build included (default 2.8)")
    p.add_argument("--res", type=int, default=80, help="image width and height of the synthetic scene (default 80)")
    p.add_argument("--views", type=int, default=60, help="number of synthetic views (default 60)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (or progress lines in a log)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.data.synthetic import generate
    from ngpkit.evaluation import held_out, views_named
    from ngpkit.imsave import save_png
    from ngpkit.metrics import psnr
    from ngpkit.ops.native import load
    from ngpkit.runs import start_session
    from ngpkit.tasks import build_config, get_method

    start = time.perf_counter()
    data_dir = args.out / "scene"
    if not (data_dir / "transforms_train.json").is_file():
        print(f"generating a {args.res}x{args.res} synthetic scene with {args.views} views in {data_dir} ...")
        generate(data_dir, res=args.res, views=args.views, seed=0)
    load("hashgrid")  # all kernels live in one module: build it (saying so) before the training clock starts
    method = get_method("ngp")
    render_budget = 15.0
    minutes = max((args.max_minutes * 60.0 - (time.perf_counter() - start) - render_budget) / 60.0, 0.25)
    config = build_config(method, "cpu", overrides={
        "data.path": str(data_dir.resolve()), "model.log2_T": 17, "model.n_max": 512,
        "rays.target_samples": 2**15, "loop.steps": 100000, "loop.val_every": 0, "loop.max_minutes": minutes,
        "loop.progress": not args.no_progress, "loop.tensorboard": False})
    session = start_session(method, config, args.out / "run", torch.device("cpu"), preset="cpu",
                            force=True)  # a demo again moves the last one aside (RUN.replaced-<time>)
    print(f"training Instant-NGP for {minutes * 60:.0f} s ...")
    summary = session.fit()
    scene, task, run_dir = session.scene, session.task, session.run_dir
    views = held_out(scene, preference=("test", "val"))
    scores = []
    for index in views.indices[:4]:
        out = task.render_view(scene, index)
        gt = scene.image_float(index)
        scores.append(psnr(out["rgb"], gt))
        save_png(run_dir / "novel_views" / f"{Path(scene.names[index]).name}.png", np.concatenate([out["rgb"], gt], 1))
    elapsed = time.perf_counter() - start
    print(f"validation PSNR {summary.get('psnr', float('nan')):.2f} dB ({views_named(summary.get('split', '?'))}) "
          f"after {summary.get('step', 0)} steps; novel-view PSNR {np.mean(scores):.2f} dB over {len(scores)} "
          f"{views_named(views.label)}")
    print(f"renders: {run_dir / 'novel_views'}   total time {elapsed:.0f} s")
    from ngpkit.report import write_report

    print(f"report: {write_report(run_dir)}")
    return 0
