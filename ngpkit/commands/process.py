"""`ngp process video|images|colmap`: a capture -> a trainable instant-ngp scene, in-process
structure from motion with pycolmap on the CPU (the work itself lives in ngpkit.process)."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from ngpkit.commands.common import positive_int


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value}")
    return value


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="scene folder to write (required)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out (only once the new scene is complete)")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of text")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _sfm_options(p: argparse.ArgumentParser, video: bool) -> None:
    from ngpkit.process.mapping import MAPPERS
    from ngpkit.process.sfm import CAMERA_MODELS, MATCHERS, STATIC_BACKGROUND, SfmOptions

    d = SfmOptions()
    g = p.add_argument_group("structure from motion")
    g.add_argument(
        "--matcher", choices=MATCHERS, default="auto",
        help="image pairs to match: all (exhaustive), or each with its --overlap neighbours in name order "
        "(sequential); auto: " + ("sequential for video frames" if video else "exhaustive up to 200 images, else sequential")
        + " (default auto)",
    )  # fmt: skip
    g.add_argument(
        "--camera-model", choices=list(CAMERA_MODELS), default="auto",
        help="COLMAP camera model; auto is simple_radial (one focal length, one radial term); opencv adds "
        "k2 p1 p2, opencv_fisheye is the equidistant fisheye (default auto)",
    )  # fmt: skip
    if not video:
        g.add_argument("--single-camera", action="store_true", help="all photos share one camera (by default one per image size and EXIF focal length)")
        g.add_argument(
            "--max-side", type=positive_int, default=d.max_side,
            help=f"longest side features are extracted at; the scene keeps the full images (default {d.max_side})",
        )  # fmt: skip
    g.add_argument("--max-features", type=positive_int, default=d.max_features, help=f"SIFT features per image, largest scales first; matching time grows with its square (default {d.max_features})")
    g.add_argument("--overlap", type=positive_int, default=d.overlap, help=f"sequential matcher: neighbours each image is matched with, plus quadratic steps beyond (default {d.overlap})")
    g.add_argument("--ransac-trials", type=positive_int, default=d.ransac_trials, help=f"RANSAC iterations at most when verifying a pair (default {d.ransac_trials})")
    g.add_argument(
        "--static-background", choices=STATIC_BACKGROUND, default=d.static_background,
        help="auto: when most images share a background that stays still while the subject turns (a turntable), "
        "drop its matches before mapping; keep: map every match (default auto)",
    )  # fmt: skip
    g.add_argument(
        "--mapper", choices=MAPPERS, default=d.mapper,
        help="incremental (COLMAP's) or global (GLOMAP-style) mapping; auto: incremental, then global when the "
        "model looks degenerate (images left out or placed against their matches), the better model kept (default auto)",
    )  # fmt: skip
    g.add_argument(
        "--mapper-seconds", type=_positive_float, default=d.mapper_seconds,
        help=f"the incremental mapper stops after this many seconds and keeps what it has (default {d.mapper_seconds:g})",
    )  # fmt: skip
    g.add_argument("--min-registered", type=_fraction, default=0.5, help="fail when fewer than this fraction of the images register (default 0.5)")
    g.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    g.add_argument("--threads", type=int, default=d.threads, help=f"CPU threads, -1 for all cores (default {d.threads})")


def register(subparsers) -> None:
    parser = subparsers.add_parser("process", help="photos, a video or a COLMAP model -> a trainable scene (structure from motion)")
    actions = parser.add_subparsers(dest="process_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 1)[1])

    video = actions.add_parser("video", help="keep the sharpest frame per window of a video, then run structure from motion")
    video.add_argument("video", type=Path, help="video file (anything ffmpeg decodes)")
    _common(video)
    g = video.add_argument_group("frames")
    pick = g.add_mutually_exclusive_group()
    pick.add_argument("--frames", type=positive_int, help="split the video into N equal windows, one frame each (default 100)")
    pick.add_argument("--fps", type=_positive_float, help="one frame per 1/F seconds instead of --frames")
    g.add_argument("--max-side", type=positive_int, default=1600, help="longest side of the frames written and matched (default 1600)")
    _sfm_options(video, video=True)
    video.set_defaults(func=video_handler)

    images = actions.add_parser("images", help="structure from motion on a folder of photos")
    images.add_argument("images", type=Path, help="folder of photos (.jpg .png .tif .bmp .webp; EXIF orientation applied)")
    _common(images)
    _sfm_options(images, video=False)
    images.set_defaults(func=images_handler)

    colmap = actions.add_parser("colmap", help="write the scene from an existing COLMAP model")
    colmap.add_argument("model", type=Path, help="COLMAP model folder (cameras, images, points3D as .bin or .txt; or one holding sparse/0)")
    colmap.add_argument("image_dir", type=Path, help="folder of the images the model names")
    _common(colmap)
    colmap.set_defaults(func=colmap_handler)


def _options(args: argparse.Namespace):
    from ngpkit.process.sfm import SfmOptions

    return SfmOptions(
        matcher=args.matcher,
        camera_model=args.camera_model,
        single_camera=getattr(args, "single_camera", False),
        max_side=args.max_side,
        max_features=args.max_features,
        overlap=args.overlap,
        ransac_trials=args.ransac_trials,
        static_background=args.static_background,
        mapper=args.mapper,
        mapper_seconds=args.mapper_seconds,
        seed=args.seed,
        threads=args.threads,
    )


def _show(args: argparse.Namespace, run) -> int:
    """Run, print warnings as `ngp: warning: ...` lines and the report."""
    from ngpkit.process.report import summary

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            report = run()
        finally:
            for text in dict.fromkeys(str(w.message) for w in caught):
                print(f"ngp: warning: {text}", file=sys.stderr)
    print(json.dumps(report, indent=2) if args.json else summary(report))
    return 0


def video_handler(args: argparse.Namespace) -> int:
    from ngpkit.process.pipeline import process_video

    frames = args.frames if args.frames or args.fps else 100
    return _show(args, lambda: process_video(
        args.video, args.out, frames=frames, fps=args.fps, max_side=args.max_side, options=_options(args),
        force=args.force, min_registered=args.min_registered, progress=not args.no_progress,
    ))  # fmt: skip


def images_handler(args: argparse.Namespace) -> int:
    from ngpkit.process.pipeline import process_images

    return _show(args, lambda: process_images(
        args.images, args.out, options=_options(args), force=args.force,
        min_registered=args.min_registered, progress=not args.no_progress,
    ))  # fmt: skip


def colmap_handler(args: argparse.Namespace) -> int:
    from ngpkit.process.pipeline import process_colmap

    return _show(args, lambda: process_colmap(args.model, args.image_dir, args.out, force=args.force))
