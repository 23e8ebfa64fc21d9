"""`ngp eval`: score a trained run on held-out views (PSNR, SSIM, LPIPS) per DESIGN.md §3."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ngpkit.runio import write_json


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a run on held-out views",
                              description="Render a split's views, write them beside ground truth, report "
                                          "per-view and mean PSNR, SSIM and LPIPS (AlexNet).")
    p.add_argument("run", type=Path, help="run directory")
    p.add_argument("--data", type=Path, help="another copy of the same scene (reuses the run's normalisation)")
    p.add_argument("--split", default="test", help="split to evaluate (test, val, ...)")
    p.add_argument("--every", type=int, default=1, help="evaluate every K-th view")
    p.add_argument("--json", type=Path, help="write the results as JSON here")
    p.add_argument("--out", type=Path, help="folder for renders (default RUN/eval_<split>)")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.lpips import lpips_available
    from ngpkit.run import open_run

    _, task, scene = open_run(args.run, args.data, args.device)
    indices = [int(i) for i in scene.split_indices(args.split)[:: max(args.every, 1)]]
    out_dir = args.out or args.run / f"eval_{args.split}"
    with_lpips = not args.no_lpips and lpips_available()
    result = task.evaluate(scene, indices, out_dir, with_lpips=with_lpips)
    result["split"] = args.split
    result["protocol"] = ("held-out views, images in [0,1], composited on white for Blender data, "
                          "PSNR averaged per view, SSIM 11x11 Gaussian sigma 1.5 K=(0.01,0.03), LPIPS AlexNet")
    for v in result["views"]:
        lp = "n/a" if v["lpips"] is None else f"{v['lpips']:.4f}"
        print(f"{v['name']:<32} PSNR {v['psnr']:6.2f}  SSIM {v['ssim']:.4f}  LPIPS {lp}")
    m = result["mean"]
    lp = "unavailable" if m["lpips"] is None else f"{m['lpips']:.4f}"
    print(f"mean over {len(indices)} views: PSNR {m['psnr']:.2f}  SSIM {m['ssim']:.4f}  LPIPS {lp}")
    if not with_lpips and not args.no_lpips:
        print("LPIPS unavailable: its AlexNet weights were not found (see README, 'LPIPS').")
    elif with_lpips and m["lpips"] is None:
        print("LPIPS skipped: AlexNet needs views of at least 31 pixels on each side.")
    write_json(out_dir / "metrics.json", result)
    if args.json:
        write_json(args.json, result)
    return 0
