"""`ngp capture VIDEO_OR_PHOTO_DIR --out DIR`: process -> train -> eval -> video -> textured mesh ->
DIR/index.html in one command, each stage skipped on a rerun once it has finished with the same
inputs (the work is `ngpkit.capture`; docs/capture.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ngpkit.capture import options as defaults
from ngpkit.commands.common import add_device, check_device, positive_int
from ngpkit.commands.process import _positive_float


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "capture", help="a video or photos -> a trained scene, its video, a textured mesh and a page (one command)",
        description="Process a video or a folder of photos into a posed scene (ngp process), train Instant-NGP on "
                    "it (ngp train), score the held-out views (ngp eval), render an orbit (or, for forward-facing "
                    "captures, a spiral) video (ngp render), export a textured GLB (ngp export mesh --texture) and "
                    "write DIR/index.html, which opens from the file system with no network. DIR/capture.json "
                    "records the finished stages: the same command again skips them (an interrupted training "
                    "resumes from its checkpoint), and changed options redo only the stages they affect.")
    p.add_argument("source", type=Path, metavar="VIDEO_OR_PHOTO_DIR", help="a video file, or a folder of photos")
    p.add_argument("--out", type=Path, required=True, help="capture folder (required): scene/, run/, eval/, "
                                                           "video.mp4, mesh.glb, index.html, capture.json")
    t = p.add_argument_group("training")
    t.add_argument("--max-minutes", type=_positive_float,
                   help=f"training's wall-clock budget (default {defaults.DEFAULT_MINUTES:g} when --steps is not "
                        "given either; with --steps alone, steps are the only limit)")
    t.add_argument("--steps", type=positive_int, help="training steps at most")
    t.add_argument("--preset", help="a named configuration of Instant-NGP (paper, cpu, gpu, ...)")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a training config field, as `ngp train --set` (repeatable)")
    s = p.add_argument_group("processing")
    s.add_argument("--frames", type=positive_int,
                   help=f"video input: frames kept, the sharpest of each window (default {defaults.DEFAULT_FRAMES})")
    v = p.add_argument_group("video")
    v.add_argument("--video-res", type=positive_int, default=defaults.PREVIEW_SIDE,
                   help="the video's longer side in pixels, at most the training images' (default %(default)s: a "
                        "preview that costs minutes on a CPU)")
    v.add_argument("--video-frames", type=positive_int, default=defaults.VIDEO_FRAMES,
                   help="frames of the video (default %(default)s)")
    v.add_argument("--video-fps", type=_positive_float, default=defaults.VIDEO_FPS,
                   help="frames per second (default %(default)s)")
    m = p.add_argument_group("mesh")
    m.add_argument("--mesh-res", type=positive_int, default=defaults.MESH_RES,
                   help="marching-cubes grid points per axis (default %(default)s)")
    m.add_argument("--mesh-threshold", type=float, default=defaults.MESH_THRESHOLD,
                   help="density iso-level of the surface (default %(default)s)")
    m.add_argument("--faces", type=positive_int, default=defaults.MESH_FACES,
                   help="decimate the surface to about this many faces before unwrapping it (default %(default)s)")
    m.add_argument("--texture-size", type=positive_int, default=defaults.TEXTURE_SIZE,
                   help="side of the baked texture in pixels (default %(default)s)")
    m.add_argument("--min-piece", type=float, default=defaults.MIN_PIECE,
                   help="drop pieces with fewer faces than this fraction of the largest (default %(default)s)")
    p.add_argument("--no-lpips", action="store_true", help="score held-out views without LPIPS")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (plain lines still mark the stages)")
    add_device(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.capture import CaptureInterrupted, CaptureOptions, run_capture
    from ngpkit.tasks.config import parse_set

    check_device(args.device)
    options = CaptureOptions(
        source=args.source, out=args.out, max_minutes=args.max_minutes, steps=args.steps, preset=args.preset,
        settings=parse_set(args.set), frames=args.frames, video_res=args.video_res, video_frames=args.video_frames,
        video_fps=args.video_fps, mesh_res=args.mesh_res, mesh_threshold=args.mesh_threshold, faces=args.faces,
        texture_size=args.texture_size, min_piece=args.min_piece, lpips=not args.no_lpips, device=args.device,
        progress=not args.no_progress)
    try:
        records = run_capture(options)
    except CaptureInterrupted as stop:
        print(f"ngp: interrupted ({stop}): training stopped with its checkpoint saved; the same command resumes it",
              file=sys.stderr)
        return 130
    from ngpkit.evaluation import views_named

    evaluation = records["eval"]["summary"]
    if "mean" in evaluation:
        m = evaluation["mean"]
        print(f"held-out ({evaluation['views']} {views_named(evaluation['label'])}): PSNR {m['psnr']:.2f}"
              + "".join(f"  {k.upper()} {m[k]:.4f}" for k in ("ssim", "lpips") if m.get(k) is not None))
    for name in ("video", "mesh", "page"):
        print(f"{name}: {args.out / records[name]['summary']['file']}")
    return 0
