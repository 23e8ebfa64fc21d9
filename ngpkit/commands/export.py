"""`ngp export mesh|pointcloud RUN`: geometry from a trained NeRF or Instant-NGP run."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import DEVICE_HELP, default_device, open_radiance_run


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a mesh or point cloud from a trained run")
    sub = p.add_subparsers(dest="export_kind", metavar="KIND", required=True)
    m = sub.add_parser("mesh", help="marching-cubes mesh with vertex colours (PLY or OBJ)")
    m.add_argument("run", type=Path, help="run directory of a NeRF or Instant-NGP run")
    m.add_argument("--data", type=Path, help="another copy of the scene (default: the run's)")
    m.add_argument("--out", type=Path, required=True, help="FILE.ply or FILE.obj")
    m.add_argument("--resolution", type=int, default=256, help="grid points per axis (default 256)")
    m.add_argument("--threshold", type=float, default=10.0, help="density iso-level (default 10)")
    m.add_argument("--min-piece", type=float, default=0.01,
                   help="drop pieces with fewer faces than this fraction of the largest (default 0.01; 0 keeps all)")
    m.add_argument("--device", default=default_device(), help=DEVICE_HELP)
    m.set_defaults(func=run_mesh)
    c = sub.add_parser("pointcloud", help="coloured points from rendered depth of training views (PLY)")
    c.add_argument("run", type=Path, help="run directory of a NeRF or Instant-NGP run")
    c.add_argument("--data", type=Path, help="another copy of the scene (default: the run's)")
    c.add_argument("--out", type=Path, required=True, help="FILE.ply")
    c.add_argument("--every", type=int, default=10, help="use every K-th training view (default 10)")
    c.add_argument("--min-opacity", type=float, default=0.9, help="keep pixels rendered at least this opaque (default 0.9)")
    c.add_argument("--device", default=default_device(), help=DEVICE_HELP)
    c.set_defaults(func=run_pointcloud)


def run_mesh(args: argparse.Namespace) -> int:
    from ngpkit.errors import NgpError
    from ngpkit.export.geometry import export_mesh

    if args.out.suffix.lower() not in (".ply", ".obj"):
        raise NgpError(f"{args.out}: mesh output must be .ply or .obj")
    task, _ = open_radiance_run(args.run, args.data, args.device, "export")
    path, dropped = export_mesh(task, args.out, args.resolution, args.threshold, args.min_piece)
    import trimesh

    mesh = trimesh.load(path, process=False)
    print(f"wrote {path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces "
          f"({dropped} small piece(s) dropped)")
    return 0


def run_pointcloud(args: argparse.Namespace) -> int:
    from ngpkit.export.geometry import export_pointcloud

    task, scene = open_radiance_run(args.run, args.data, args.device, "export")
    n = export_pointcloud(task, scene.rig(), args.out, args.every, args.min_opacity)
    print(f"wrote {args.out}: {n} points")
    return 0

