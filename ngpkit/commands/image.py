"""`ngp image fit|render`: fit one image with a 2D hash-grid field, render it at any resolution.

`ngp image fit IMAGE` is `ngp train IMAGE --method image` (same options, `--resume` included).
A run holds the common files (config.json, frame.json, checkpoint.pt, metrics.json(l), report)
plus reconstruction.png (full resolution; reconstruction_preview.png above 64 Mpx) and
crop_comparison.png ([zoomed reconstruction | original] of a crop).

`ngp image render RUN --out FILE` renders the whole image (`--scale` resizes it) or a crop of it
(`--crop LEFT,TOP,WIDTH,HEIGHT` in output pixels); .tif output is written tile by tile (tiled,
deflate), so any size fits in memory; .png / .jpg / .exr are built in memory and refused above
MAX_IN_MEMORY_PIXELS.
"""

from __future__ import annotations

import argparse
import math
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
    render.add_argument("--out", type=Path, required=True,
                        help="output file: .tif (tiled, any size), .png, .jpg or .exr")
    render.add_argument("--scale", type=float, default=1.0, help="output size relative to the source image (default 1)")
    render.add_argument("--crop", metavar="LEFT,TOP,WIDTH,HEIGHT",
                        help="render only this rectangle of the (scaled) output, in its pixels")
    render.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                        help="torch device (default: cuda when available, else cpu)")
    render.set_defaults(func=run_render)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def open_image_run(run_dir: Path, device: str = "cpu"):
    """The ImageTask of an image run (weights loaded; the source image is not read)."""
    from ngpkit.commands.common import check_device
    from ngpkit.runs import open_run

    opened = open_run(run_dir, device=check_device(device))
    if opened.info.method.name != "image":
        raise RunError(f"{run_dir}: not an image run (method {opened.info.method.name})")
    return opened.task


MAX_IN_MEMORY_PIXELS = 1 << 28  # .png / .jpg / .exr outputs are whole arrays: 768 MB of uint8 RGB at most


def parse_crop(text: str, width: int, height: int) -> tuple[int, int, int, int]:
    """LEFT,TOP,WIDTH,HEIGHT inside a width × height output; NgpError otherwise."""
    try:
        left, top, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise NgpError(f"--crop expects LEFT,TOP,WIDTH,HEIGHT (integers), got '{text}'") from None
    if left < 0 or top < 0 or w < 1 or h < 1 or left + w > width or top + h > height:
        raise NgpError(f"--crop {text} is not inside the {width}x{height} output")
    return left, top, w, h


def run_render(args: argparse.Namespace) -> int:
    import numpy as np

    from ngpkit.imageio_utils import check_tiled_tiff, write_exr, write_image, write_tiled_tiff
    from ngpkit.memory import format_bytes
    from ngpkit.tasks.image import render_region

    if not (math.isfinite(args.scale) and args.scale > 0):
        raise NgpError(f"--scale must be a positive number, got {args.scale}")
    suffix = args.out.suffix.lower()
    if suffix not in (".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        raise NgpError(f"{args.out}: unsupported output format '{args.out.suffix}' (use .tif, .png, .jpg or .exr)")
    task = open_image_run(args.run, args.device)
    width = max(1, int(round(task.width * args.scale)))
    height = max(1, int(round(task.height * args.scale)))
    left, top, w, h = parse_crop(args.crop, width, height) if args.crop else (0, 0, width, height)
    chunk = task.config.eval.render_chunk
    dtype = np.float16 if suffix == ".exr" else np.uint8

    def region(x: int, y: int, rw: int, rh: int) -> np.ndarray:
        return render_region(task.field, width, height, left + x, top + y, rw, rh, task.linear, chunk, dtype)

    if suffix in (".tif", ".tiff"):
        check_tiled_tiff(args.out, w, h, np.uint8)
        print(f"rendering {w}x{h} ({w * h / 1e6:,.1f} Mpx, {format_bytes(w * h * 3)} uncompressed) to {args.out}")
        write_tiled_tiff(args.out, w, h, np.uint8, region)
    elif w * h > MAX_IN_MEMORY_PIXELS:
        raise NgpError(f"{args.out}: a {w}x{h} {suffix[1:].upper()} would be built whole in memory "
                       f"(about {w * h * 3 * np.dtype(dtype).itemsize / 2**30:.1f} GiB); write a .tif "
                       f"(tiled, any size) or render a --crop")
    elif suffix == ".exr":
        write_exr(args.out, region(0, 0, w, h))
    else:
        write_image(args.out, region(0, 0, w, h), linear=task.linear)
    what = f"crop {w}x{h} at ({left}, {top}) of {width}x{height}" if args.crop else f"{width}x{height}"
    print(f"wrote {args.out} ({what})")
    return 0
