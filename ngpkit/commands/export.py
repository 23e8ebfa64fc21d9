"""`ngp export mesh|pointcloud RUN`: geometry from a trained NeRF or Instant-NGP run."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a mesh or point cloud from a trained run")
    sub = p.add_subparsers(dest="export_kind", metavar="KIND", required=True)
    m = sub.add_parser("mesh", help="marching-cubes mesh with vertex colours (PLY or OBJ)")
    m.add_argument("run", type=Path)
    m.add_argument("--out", type=Path, required=True, help="FILE.ply or FILE.obj")
    m.add_argument("--resolution", type=int, default=256, help="grid points per axis")
    m.add_argument("--threshold", type=float, default=10.0, help="density iso-level")
    m.add_argument("--min-piece", type=float, default=0.0,
                   help="drop pieces with fewer faces than this fraction of the largest (e.g. 0.01)")
    m.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    m.set_defaults(func=run_mesh)
    c = sub.add_parser("pointcloud", help="coloured points from rendered depth of training views (PLY)")
    c.add_argument("run", type=Path)
    c.add_argument("--out", type=Path, required=True, help="FILE.ply")
    c.add_argument("--every", type=int, default=10, help="use every K-th training view")
    c.add_argument("--min-opacity", type=float, default=0.9)
    c.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    c.set_defaults(func=run_pointcloud)


def run_mesh(args: argparse.Namespace) -> int:
    from ngpkit.errors import NgpError
    from ngpkit.export.radiance_mesh import export_mesh
    from ngpkit.run import open_run

    if args.out.suffix.lower() not in (".ply", ".obj"):
        raise NgpError(f"{args.out}: mesh output must be .ply or .obj")
    _, task, _ = open_run(args.run, device=args.device)
    path = export_mesh(task, args.out, args.resolution, args.threshold, args.min_piece)
    import trimesh

    mesh = trimesh.load(path, process=False)
    print(f"wrote {path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")
    return 0


def run_pointcloud(args: argparse.Namespace) -> int:
    from ngpkit.export.radiance_mesh import export_pointcloud
    from ngpkit.run import open_run

    _, task, _ = open_run(args.run, device=args.device)
    n = export_pointcloud(task, args.out, args.every, args.min_opacity)
    print(f"wrote {args.out}: {n} points")
    return 0
