"""`ngp render`: render a split's views of a trained run (RGB, depth and opacity images)."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tqdm import tqdm


def register(subparsers) -> None:
    p = subparsers.add_parser("render", help="render views of a trained run",
                              description="Render RGB, depth (colour-mapped) and opacity images for a split.")
    p.add_argument("run", type=Path, help="run directory")
    p.add_argument("--split", default="test", help="split whose cameras to render")
    p.add_argument("--data", type=Path, help="another copy of the same scene")
    p.add_argument("--every", type=int, default=1, help="render every K-th view")
    p.add_argument("--out", type=Path, help="output folder (default RUN/render_<split>)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.imsave import save_depth_png, save_png
    from ngpkit.run import open_run

    _, task, scene = open_run(args.run, args.data, args.device)
    indices = [int(i) for i in scene.split_indices(args.split)[:: max(args.every, 1)]]
    out_dir = args.out or args.run / f"render_{args.split}"
    for index in tqdm(indices, desc="render"):
        out = task.render_view(scene, index)
        stem = scene.names[index].replace("/", "_")
        save_png(out_dir / f"{stem}.png", out["rgb"])
        save_depth_png(out_dir / f"{stem}_depth.png", out["depth"], out["opacity"])
        save_png(out_dir / f"{stem}_opacity.png", out["opacity"])
    print(f"rendered {len(indices)} views to {out_dir}")
    return 0
