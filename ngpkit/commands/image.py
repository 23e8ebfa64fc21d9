"""`ngp image fit|render`: fit one image with a 2D hash-grid field, render it at any resolution.

`ngp image fit IMAGE` is `ngp train IMAGE --method image` (same options, `--resume` included).
A run holds the common files (config.json, frame.json, checkpoint.pt, metrics.json(l), report)
plus reconstruction.png (full resolution) and crop_comparison.png ([zoomed reconstruction |
original] of a crop).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ngpkit.errors import NgpError, RunError


def register(subparsers) -> None:
    p = subparsers.add_parser("image", help="fit an image with a hash-grid field (gigapixel task)",
                              description="Image fitting as in Instant-NGP: uv -> RGB with a 2D hash grid.")
    sub = p.add_subparsers(dest="image_command", metavar="ACTION")
    # `fit` is parsed by `ngp train` (see ngpkit.cli); listed here for --help.
    sub.add_parser("fit", help="fit an image (PNG, JPEG, EXR, ...): `ngp image fit IMAGE --help` for options",
                   add_help=False)

    render = sub.add_parser("render", help="render a fitted image at any resolution")
    render.add_argument("run", type=Path, help="run directory of `ngp image fit`")
    render.add_argument("--out", type=Path, required=True, help="output file (.png, .jpg or .exr)")
    render.add_argument("--scale", type=float, default=1.0, help="output size relative to the source image (default 1)")
    render.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                        help="torch device (default: cuda when available, else cpu)")
    render.set_defaults(func=run_render)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def open_image_run(run_dir: Path, device: str = "cpu"):
    """The ImageTask of an image run (weights loaded; the source image is not read)."""
    from ngpkit.runs import open_run

    opened = open_run(run_dir, device=device)
    if opened.info.method.name != "image":
        raise RunError(f"{run_dir}: not an image run (method {opened.info.method.name})")
    return opened.task


def run_render(args: argparse.Namespace) -> int:
    import numpy as np

    from ngpkit.imageio_utils import write_exr, write_image
    from ngpkit.tasks.image import render_image

    if args.scale <= 0:
        raise NgpError(f"--scale must be positive, got {args.scale}")
    suffix = args.out.suffix.lower()
    if suffix not in (".exr", ".png", ".jpg", ".jpeg"):
        raise NgpError(f"{args.out}: unsupported output format '{args.out.suffix}' (use .png, .jpg or .exr)")
    task = open_image_run(args.run, args.device)
    width = max(1, int(round(task.width * args.scale)))
    height = max(1, int(round(task.height * args.scale)))
    chunk = task.config.eval.render_chunk
    if suffix == ".exr":
        write_exr(args.out, render_image(task.field, width, height, task.linear, chunk, np.float16))
    else:
        write_image(args.out, render_image(task.field, width, height, task.linear, chunk, np.uint8), linear=task.linear)
    print(f"wrote {args.out} ({width}x{height})")
    return 0
