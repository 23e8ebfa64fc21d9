"""`ngp sdf fit|eval|render|mesh`: fit a mesh's signed distance with a 3D hash-grid field.

A run directory holds config.json (SDF and loop configs, the mesh normalisation), checkpoint.pt,
metrics.json (the Trainer's final/history plus top-level `iou`, `iou_near_surface`,
`samples_per_s` and, after meshing, `chamfer`, `watertight`, `components`), mesh.ply (marching
cubes, in the input mesh's coordinates) and render.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from ngpkit.errors import NgpError, RunError


def register(subparsers) -> None:
    p = subparsers.add_parser("sdf", help="fit a mesh's signed distance with a hash-grid field",
                              description="SDF fitting as in Instant-NGP: x -> signed distance, 3D hash grid.")
    sub = p.add_subparsers(dest="sdf_command", metavar="ACTION")
    device = "cuda" if torch.cuda.is_available() else "cpu"

    fit = sub.add_parser("fit", help="fit a mesh (OBJ, PLY, STL, OFF, GLB)")
    fit.add_argument("mesh", type=Path, help="triangle mesh file")
    fit.add_argument("--out", type=Path, help="run directory (default: runs/<name>-sdf-<time>)")
    fit.add_argument("--steps", type=int, help="stop after this many steps (default 100000, or 10000 without --max-minutes)")
    fit.add_argument("--max-minutes", type=float, help="stop after this many minutes of training")
    fit.add_argument("--log2-T", dest="log2_T", type=int, default=19, help="hash table size per level, 2^T")
    fit.add_argument("--levels", type=int, default=16, help="number of levels L")
    fit.add_argument("--n-min", type=int, default=16, help="coarsest grid resolution")
    fit.add_argument("--n-max", type=int, default=2048, help="finest grid resolution")
    fit.add_argument("--batch", type=int, default=1 << 16, help="training points per step (default 2^16)")
    fit.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate")
    fit.add_argument("--sign", default="auto", choices=["auto", "pseudonormal", "winding"],
                     help="ground-truth sign (auto: pseudonormal, winding number near open edges)")
    fit.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"], help="MLP matmul precision")
    fit.add_argument("--mesh-resolution", type=int, default=256, help="marching-cubes grid after fitting (0: none)")
    fit.add_argument("--val-every", type=int, default=0, help="validate (IoU) every N steps")
    fit.add_argument("--val-minutes", type=float, default=0.5, help="also validate every M training minutes")
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--backend", default="auto", choices=["auto", "torch", "native"], help="kernel backend")
    fit.add_argument("--device", default=device)
    fit.add_argument("--no-progress", action="store_true", help="no progress bar")
    fit.set_defaults(func=run_fit)

    ev = sub.add_parser("eval", help="IoU and Chamfer distance against a ground-truth mesh")
    ev.add_argument("run", type=Path, help="run directory of `ngp sdf fit`")
    ev.add_argument("--mesh", type=Path, help="ground-truth mesh (default: the one the run was fitted to)")
    ev.add_argument("--json", type=Path, help="write the metrics here as JSON")
    ev.add_argument("--points", type=int, default=1 << 20, help="evaluation points per set (uniform, near surface)")
    ev.add_argument("--resolution", type=int, default=256, help="marching-cubes grid for the Chamfer distance")
    ev.add_argument("--device", default=device)
    ev.set_defaults(func=run_eval)

    render = sub.add_parser("render", help="sphere-traced normal image of the fitted surface")
    render.add_argument("run", type=Path)
    render.add_argument("--out", type=Path, required=True, help="output PNG")
    render.add_argument("--res", type=int, default=512, help="image width and height")
    render.add_argument("--azimuth", type=float, default=30.0, help="camera azimuth in degrees")
    render.add_argument("--elevation", type=float, default=20.0, help="camera elevation in degrees")
    render.add_argument("--up", default="0,1,0", help="world up axis, e.g. 0,0,1")
    render.add_argument("--device", default=device)
    render.set_defaults(func=run_render)

    mesh = sub.add_parser("mesh", help="marching-cubes mesh of the fitted surface")
    mesh.add_argument("run", type=Path)
    mesh.add_argument("--out", type=Path, required=True, help="output .ply or .obj")
    mesh.add_argument("--resolution", type=int, default=256, help="grid points per axis")
    mesh.add_argument("--unit", action="store_true", help="keep unit-cube coordinates (default: the input mesh's)")
    mesh.add_argument("--device", default=device)
    mesh.set_defaults(func=run_mesh)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def run_fit(args: argparse.Namespace) -> int:
    from ngpkit.mesh_sdf import MeshSDF
    from ngpkit.ops import set_backend
    from ngpkit.runio import read_json, write_json
    from ngpkit.tasks.sdf import SdfConfig, SdfTask
    from ngpkit.train import TrainConfig, Trainer

    set_backend(args.backend)
    config = SdfConfig(mesh=str(args.mesh.resolve()), sign=args.sign, n_levels=args.levels, log2_T=args.log2_T,
                       n_min=args.n_min, n_max=args.n_max,
                       batch=args.batch, precision=args.precision)
    gt, normalization = MeshSDF.from_file(args.mesh, config.margin, config.sign)
    steps = args.steps if args.steps is not None else (100000 if args.max_minutes else 10000)
    train = TrainConfig(steps=steps, max_minutes=args.max_minutes, lr=args.lr, val_every=args.val_every,
                        val_minutes=args.val_minutes, checkpoint_every=0, seed=args.seed,
                        progress=not args.no_progress)
    run_dir = args.out or Path("runs") / f"{args.mesh.stem}-sdf-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir.mkdir(parents=True, exist_ok=True)
    task = SdfTask(config, gt, normalization, args.device)
    write_json(run_dir / "config.json", {"kind": "sdf", "sdf": config, "train": train, "normalization": normalization,
                                         "mesh_closed": gt.closed, "precision": task.field.mlp.precision})
    print(f"run: {run_dir}  mesh: {len(gt.faces):,} faces ({'closed' if gt.closed else 'open edges'})  "
          f"table entries: {task.field.encoding.meta.total_entries:,}  precision: {task.field.mlp.precision}")
    trainer = Trainer(task, train, run_dir)
    summary = trainer.fit()
    if not summary:
        return 130
    metrics = read_json(run_dir / "metrics.json")
    metrics.update({"iou": summary["iou"], "iou_near_surface": summary["iou_near_surface"], "steps": trainer.step,
                    "train_seconds": trainer.train_seconds,
                    "samples_per_s": trainer.step * config.batch / max(trainer.train_seconds, 1e-9)})
    if args.mesh_resolution:
        from ngpkit.export.marching import write_mesh
        from ngpkit.tasks.sdf import chamfer_distance, field_mesh, mesh_report

        mesh = field_mesh(task.field, args.mesh_resolution, config.chunk)
        metrics.update(mesh_report(mesh))
        metrics["chamfer"] = chamfer_distance(mesh, gt)
        out_mesh = mesh.copy()
        out_mesh.vertices = normalization.from_unit(out_mesh.vertices)
        write_mesh(run_dir / "mesh.ply", out_mesh)
    write_json(run_dir / "metrics.json", metrics)
    shown = ", ".join(f"{k} {metrics[k]:.4g}" if isinstance(metrics[k], float) else f"{k} {metrics[k]}"
                      for k in ("iou", "iou_near_surface", "chamfer", "watertight", "components") if k in metrics)
    print(f"done: step {trainer.step}, {trainer.train_seconds:.1f} s training, {shown} -> {run_dir}")
    return 0


def load_sdf_run(run_dir: Path, device: str = "cpu"):
    """(field, SdfConfig, MeshNormalization) of a finished or checkpointed SDF run."""
    from ngpkit.mesh_sdf import MeshNormalization
    from ngpkit.runio import load_checkpoint, read_json
    from ngpkit.tasks.sdf import SdfConfig, make_field

    cfg = read_json(Path(run_dir) / "config.json")
    if cfg.get("kind") != "sdf":
        raise RunError(f"{run_dir}: not an SDF run (config.json kind={cfg.get('kind')!r})")
    try:
        names = {f.name for f in dataclasses.fields(SdfConfig)}
        values = {k: v for k, v in cfg["sdf"].items() if k in names}
        values["near_sigmas"] = tuple(values.get("near_sigmas", SdfConfig.near_sigmas))
        config = SdfConfig(**values)
        norm = MeshNormalization(center=tuple(cfg["normalization"]["center"]), scale=float(cfg["normalization"]["scale"]))
    except (KeyError, TypeError) as exc:
        raise RunError(f"{Path(run_dir) / 'config.json'}: malformed SDF run config ({exc})") from exc
    field = make_field(config)
    state = load_checkpoint(run_dir)
    try:
        field.load_state_dict(state["task"]["field"])
    except (KeyError, RuntimeError) as exc:
        raise RunError(f"{Path(run_dir) / 'checkpoint.pt'}: does not match config.json ({exc})") from exc
    return field.to(device).eval(), config, norm


def run_eval(args: argparse.Namespace) -> int:
    import numpy as np

    from ngpkit.mesh_sdf import MeshSDF, load_mesh
    from ngpkit.runio import write_json
    from ngpkit.tasks.sdf import chamfer_distance, field_mesh, iou, mesh_report, predict

    field, config, norm = load_sdf_run(args.run, args.device)
    mesh_path = args.mesh or Path(config.mesh)
    mesh = load_mesh(mesh_path)
    gt = MeshSDF(norm.to_unit(np.asarray(mesh.vertices)), np.asarray(mesh.faces), config.sign)
    g = torch.Generator().manual_seed(config.eval_seed + 1)
    uniform = torch.rand(args.points, 3, generator=g)
    near = (gt.sample_surface(args.points, g) + config.eval_sigma * torch.randn(args.points, 3, generator=g)).clamp_(0, 1)
    gt_u, gt_n = gt(uniform), gt(near)
    pred_u, pred_n = predict(field, uniform, config.chunk), predict(field, near, config.chunk)
    result = {
        "iou": iou(pred_u < 0, gt_u < 0),
        "iou_near_surface": iou(pred_n < 0, gt_n < 0),
        "mae_near_surface": float((pred_n - gt_n).abs().mean()),
    }
    pred_mesh = field_mesh(field, args.resolution, config.chunk)
    result["chamfer"] = chamfer_distance(pred_mesh, gt)
    result["chamfer_mesh_units"] = result["chamfer"] / norm.scale
    result.update(mesh_report(pred_mesh))
    result.update({"mesh": str(mesh_path), "points": args.points, "resolution": args.resolution,
                   "units": "normalised cube (mesh longest side = 1 - 2*margin)", "eval_sigma": config.eval_sigma})
    if args.json:
        write_json(args.json, result)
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
    field, _, _ = load_sdf_run(args.run, args.device)
    write_png(args.out, render_normals(field, args.res, args.azimuth, args.elevation, up))
    print(f"wrote {args.out} ({args.res}x{args.res})")
    return 0


def run_mesh(args: argparse.Namespace) -> int:
    from ngpkit.export.marching import write_mesh
    from ngpkit.tasks.sdf import field_mesh, mesh_report

    field, config, norm = load_sdf_run(args.run, args.device)
    mesh = field_mesh(field, args.resolution, config.chunk)
    if not args.unit:
        mesh.vertices = norm.from_unit(mesh.vertices)
    write_mesh(args.out, mesh)
    report = mesh_report(mesh)
    print(f"wrote {args.out}: {report['vertices']:,} vertices, {report['faces']:,} faces, "
          f"watertight {report['watertight']}, {report['components']} component(s)")
    return 0
