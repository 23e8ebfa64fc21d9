"""`ngp sdf fit|eval|render|mesh`: fit a mesh's signed distance with a 3D hash-grid field.

`ngp sdf fit MESH` is `ngp train MESH --method sdf` (same options, `--resume` included). A run
holds the common files (config.json, frame.json with the mesh normalisation, checkpoint.pt,
metrics.json(l), report) plus mesh.ply (marching cubes, in the input mesh's coordinates; its
Chamfer distance, watertightness and piece count are in metrics.json's final entry).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import DEVICE_HELP, add_json, check_device, default_device, print_json
from ngpkit.errors import NgpError, RunError


def register(subparsers) -> None:
    p = subparsers.add_parser("sdf", help="fit a mesh's signed distance with a hash-grid field",
                              description="SDF fitting as in Instant-NGP: x -> signed distance, 3D hash grid.")
    sub = p.add_subparsers(dest="sdf_command", metavar="ACTION")
    device, device_help = default_device(), DEVICE_HELP
    # `fit` is parsed by `ngp train` (see ngpkit.cli); listed here for --help.
    sub.add_parser("fit", help="fit a mesh (OBJ, PLY, STL, OFF, GLB): `ngp sdf fit MESH --help` for options",
                   add_help=False)

    ev = sub.add_parser("eval", help="IoU and Chamfer distance against a ground-truth mesh")
    ev.add_argument("run", type=Path, help="run directory of `ngp sdf fit`")
    ev.add_argument("--data", type=Path, help="ground-truth mesh, e.g. after the mesh moved (default: the one the "
                                              "run was fitted to)")
    ev.add_argument("--points", type=int, default=1 << 20, help="evaluation points per set, uniform and near the "
                                                               "surface (default 2^20)")
    ev.add_argument("--res", type=int, default=256, help="marching-cubes grid points per axis for the Chamfer "
                                                         "distance (default 256)")
    add_json(ev)
    ev.add_argument("--device", default=device, help=device_help)
    ev.set_defaults(func=run_eval)

    render = sub.add_parser("render", help="sphere-traced normal image of the fitted surface")
    render.add_argument("run", type=Path, help="run directory of `ngp sdf fit`")
    render.add_argument("--out", type=Path, required=True, help="output PNG (required)")
    render.add_argument("--res", type=int, default=512, help="image width and height (default 512)")
    render.add_argument("--azimuth", type=float, default=30.0, help="camera azimuth in degrees (default 30)")
    render.add_argument("--elevation", type=float, default=20.0, help="camera elevation in degrees (default 20)")
    render.add_argument("--up", default="0,1,0", help="world up axis (default 0,1,0)")
    render.add_argument("--device", default=device, help=device_help)
    render.set_defaults(func=run_render)

    mesh = sub.add_parser("mesh", help="marching-cubes mesh of the fitted surface")
    mesh.add_argument("run", type=Path, help="run directory of `ngp sdf fit`")
    mesh.add_argument("--out", type=Path, required=True, help="output .ply or .obj (required)")
    mesh.add_argument("--res", type=int, default=256, help="marching-cubes grid points per axis (default 256)")
    mesh.add_argument("--unit", action="store_true", help="keep unit-cube coordinates (default: the input mesh's)")
    mesh.add_argument("--device", default=device, help=device_help)
    mesh.set_defaults(func=run_mesh)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def open_sdf_run(run_dir: Path, device: str = "cpu"):
    """The SdfTask of an SDF run (weights loaded; the mesh is not read)."""
    from ngpkit.runs import open_run

    opened = open_run(run_dir, device=check_device(device))
    if opened.info.method.name != "sdf":
        raise RunError(f"{run_dir}: not an SDF run (method {opened.info.method.name})")
    return opened.task


def run_eval(args: argparse.Namespace) -> int:
    import numpy as np

    from ngpkit.meshes.compare import chamfer_distance, mesh_report
    from ngpkit.meshes.sdf import MeshSDF, load_mesh
    from ngpkit.tasks.sdf import field_mesh, iou, predict, validation_points

    task = open_sdf_run(args.run, args.device)
    config, norm = task.config, task.normalization
    mesh_path = args.data or Path(config.data.path)
    if args.data is None and not mesh_path.exists():
        raise RunError(f"{args.run}: its mesh {mesh_path} is not there any more (moved?); pass --data MESH")
    mesh = load_mesh(mesh_path)
    gt = MeshSDF(norm.to_unit(np.asarray(mesh.vertices)), np.asarray(mesh.faces), config.data.sign)
    uniform, near = validation_points(gt, args.points, config.eval.sigma, config.eval.seed + 1)
    gt_u, gt_n = gt(uniform), gt(near)
    pred_u, pred_n = predict(task.field, uniform, config.eval.chunk), predict(task.field, near, config.eval.chunk)
    result = {
        "iou": iou(pred_u < 0, gt_u < 0),
        "iou_near_surface": iou(pred_n < 0, gt_n < 0),
        "mae_near_surface": float((pred_n - gt_n).abs().mean()),
    }
    pred_mesh = field_mesh(task.field, args.res, config.eval.chunk)
    result["chamfer"] = chamfer_distance(pred_mesh, gt)
    result["chamfer_mesh_units"] = result["chamfer"] / norm.scale
    result.update(mesh_report(pred_mesh))
    result.update({"mesh": str(mesh_path), "points": args.points, "resolution": args.res,
                   "units": "normalised cube (mesh longest side = 1 - 2*margin)", "eval_sigma": config.eval.sigma})
    if args.json:
        print_json(result)
        return 0
    print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in result.items()
                    if k in ("iou", "iou_near_surface", "chamfer", "watertight", "components")))
    return 0


def run_render(args: argparse.Namespace) -> int:
    from ngpkit.imageio_utils import write_png
    from ngpkit.tasks.sdf import render_normals

    try:
        up = tuple(float(v) for v in args.up.split(","))
    except ValueError as exc:
        raise NgpError(f"--up expects three comma-separated numbers, got '{args.up}'") from exc
    if len(up) != 3 or not any(up):
        raise NgpError(f"--up expects a non-zero 3-vector, got '{args.up}'")
    if args.res < 1:
        raise NgpError(f"--res must be positive, got {args.res}")
    task = open_sdf_run(args.run, args.device)
    write_png(args.out, render_normals(task.field, args.res, args.azimuth, args.elevation, up))
    print(f"wrote {args.out} ({args.res}x{args.res})")
    return 0


def run_mesh(args: argparse.Namespace) -> int:
    from ngpkit.meshes.compare import mesh_report
    from ngpkit.meshes.marching import write_mesh
    from ngpkit.tasks.sdf import field_mesh

    task = open_sdf_run(args.run, args.device)
    mesh = field_mesh(task.field, args.res, task.config.eval.chunk)
    if not args.unit:
        mesh.vertices = task.normalization.from_unit(mesh.vertices)
    write_mesh(args.out, mesh)
    report = mesh_report(mesh)
    print(f"wrote {args.out}: {report['vertices']:,} vertices, {report['faces']:,} faces, "
          f"watertight {report['watertight']}, {report['components']} component(s)")
    return 0
