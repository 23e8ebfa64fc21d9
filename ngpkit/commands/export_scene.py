"""`ngp export nerfstudio|colmap RUN --out DIR`: the run's scene (images as the run read them,
dataset-frame poses, refined where the run refined them) in nerfstudio's or COLMAP's format
(`ngpkit.export.scene_formats`). `ngpkit.commands.export` adds these parsers to its own."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import add_device, open_radiance_run, positive_int

DEFAULT_MIN_OPACITY = 0.9
FORMATS = {
    "nerfstudio": "the run's scene as nerfstudio data: DIR/transforms.json (camera_model, intrinsics, dataset-frame "
                  "poses, split lists) with images/ and masks/",
    "colmap": "the run's scene as a COLMAP model: DIR/sparse/0 (cameras, images, points3D) with images/ and masks/, "
              "as gaussian-splatting trainers read it",
}


def add_scene_exports(sub) -> None:
    """The `nerfstudio` and `colmap` subcommands of `ngp export`."""
    for kind, summary in FORMATS.items():
        p = sub.add_parser(kind, help=summary, description=summary + ". Every view of every split at the run's "
                           "resolution, poses in the dataset's frame (the refined training poses when the run "
                           "refined them).")
        p.add_argument("run", type=Path, help="run directory of a NeRF or Instant-NGP run")
        p.add_argument("--out", type=Path, required=True, help="DIR (required): the folder to write")
        p.add_argument("--data", type=Path, help="another copy of the run's dataset (default: the path in its config)")
        p.add_argument("--force", action="store_true", help="replace a non-empty --out (once the new one is complete)")
        p.add_argument("--points-every", type=positive_int, metavar="K",
                       help="add points from the rendered depth of every K-th training view ("
                            + ("sparse_pc.ply, nerfstudio's ply_file_path" if kind == "nerfstudio" else "points3D")
                            + "; default: none, a run keeps no sparse points)")
        p.add_argument("--min-opacity", type=float,
                       help=f"with --points-every: pixels rendered at least this opaque (default {DEFAULT_MIN_OPACITY})")
        if kind == "colmap":
            p.add_argument("--text", action="store_true", help="write the model as .txt files instead of .bin")
        add_device(p)
        p.set_defaults(func=run_scene_export, scene_format=kind)


def run_scene_export(args: argparse.Namespace) -> int:
    from ngpkit.errors import NgpError
    from ngpkit.export.scene_formats import scene_export, summary_line, write_colmap, write_nerfstudio
    from ngpkit.process.pipeline import check_out, keep_signal_handlers, staged_scene
    from ngpkit.progress import phase

    if args.min_opacity is not None and args.points_every is None:
        raise NgpError("--min-opacity chooses the pixels of --points-every: add --points-every K")
    min_opacity = DEFAULT_MIN_OPACITY if args.min_opacity is None else args.min_opacity
    if not 0.0 <= min_opacity < 1.0:
        raise NgpError(f"--min-opacity is an opacity in [0, 1), got {min_opacity}")
    check_out(args.out, args.force, [args.run] + ([args.data] if args.data is not None else []))
    task, _ = open_radiance_run(args.run, args.data, args.device, "export", images=True)
    export = scene_export(task, args.points_every, min_opacity)
    if args.scene_format == "colmap":
        keep_signal_handlers()  # pycolmap's logging would turn SIGTERM into a stack dump
    with phase(f"writing {len(export.files)} views as {args.scene_format} data"), staged_scene(args.out) as tmp:
        summary = write_colmap(export, tmp, args.text) if args.scene_format == "colmap" else \
            write_nerfstudio(export, tmp)
    print(summary_line(summary, args.out, f"{args.scene_format} data"))
    return 0
