"""`ngp train`: train a radiance field (Instant-NGP by default, or the paper's NeRF)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from ngpkit.errors import NgpError


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a radiance field on posed images",
                              description="Train Instant-NGP (default) or NeRF on a dataset folder.")
    p.add_argument("data", nargs="?", type=Path, help="dataset folder (Blender, instant-ngp, LLFF or COLMAP)")
    p.add_argument("--method", default="ngp", help="ngp (default) or nerf")
    p.add_argument("--preset", default=None, help="named configuration of the method (nerf: paper, cpu-small)")
    p.add_argument("--ablation", action="append", default=[],
                   help="NeRF Table 2 switches, repeatable or comma-separated: no-pe, no-viewdirs, "
                        "no-hierarchical, L5, L15, 25-images, 50-images")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a model config field (JSON value), e.g. --set log2_T=17")
    p.add_argument("--encoding", choices=["hash", "frequency", "dense"], help="ngp: position encoding")
    p.add_argument("--steps", type=int, help="stop after this many steps")
    p.add_argument("--max-minutes", type=float, help="stop after this many minutes of training")
    p.add_argument("--out", type=Path, help="run directory (default: runs/<scene>-<method>-<time>)")
    p.add_argument("--resume", type=Path, metavar="RUN", help="continue a run exactly where it stopped")
    p.add_argument("--downscale", type=int, default=1, help="downscale images by this factor")
    p.add_argument("--strict", action="store_true", help="missing images are an error")
    p.add_argument("--backend", default="auto", choices=["auto", "torch", "native"], help="kernel backend")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-every", type=int, help="validate every N steps")
    p.add_argument("--val-minutes", type=float, help="also validate every M training minutes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from ngpkit.commands.view import add_server_args

    add_server_args(p, with_flag=True)
    p.set_defaults(func=run)


def parse_overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise NgpError(f"--set expects KEY=VALUE, got '{pair}'")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def build_model_config(method, preset: str | None, ablations: list[str], overrides: dict):
    values: dict = {}
    if preset is not None:
        if preset not in method.presets:
            raise NgpError(f"method '{method.name}' has no preset '{preset}' (have: {', '.join(method.presets)})")
        values.update(method.presets[preset])
    ablations = [a.strip() for item in ablations for a in item.split(",") if a.strip()]
    if ablations:
        from ngpkit.tasks.nerf import ABLATIONS

        if method.name != "nerf":
            raise NgpError("--ablation applies to --method nerf")
        for name in ablations:
            if name not in ABLATIONS:
                raise NgpError(f"unknown ablation '{name}' (have: {', '.join(ABLATIONS)})")
            values.update(ABLATIONS[name])
    names = {f.name for f in dataclasses.fields(method.config_cls)}
    for key in overrides:
        if key not in names:
            raise NgpError(f"--set {key}: {method.config_cls.__name__} has no field '{key}' "
                           f"(fields: {', '.join(sorted(names))})")
    values.update(overrides)
    if "tags" in names and "tags" not in overrides:
        values["tags"] = ([f"preset:{preset}"] if preset else []) + [f"ablation:{a}" for a in ablations]
    return method.config_cls(**values)


def run(args: argparse.Namespace) -> int:
    from ngpkit.data.normalize import apply_normalization
    from ngpkit.heap import retain_freed_memory
    from ngpkit.ops import set_backend
    from ngpkit.run import RunInfo, load_dataset, read_run_config, write_run_config
    from ngpkit.tasks import get_method
    from ngpkit.train import TrainConfig, Trainer

    set_backend(args.backend)
    retain_freed_memory()  # steps reuse their activation memory instead of page-faulting it
    device = torch.device(args.device)
    if args.resume is not None:
        info = read_run_config(args.resume)
        run_dir = args.resume
        if args.steps is not None:
            info.train_config.steps = args.steps
        if args.max_minutes is not None:
            info.train_config.max_minutes = args.max_minutes
        info.train_config.progress = not args.no_progress
    else:
        if args.data is None:
            raise NgpError("ngp train needs a dataset folder (or --resume RUN)")
        method = get_method(args.method)
        overrides = parse_overrides(args.set)
        if args.encoding:
            overrides["encoding"] = args.encoding
        model_config = build_model_config(method, args.preset, args.ablation, overrides)
        train_values = dict(method.train_defaults)
        if hasattr(model_config, "lr"):
            train_values["lr"] = model_config.lr
        train_config = TrainConfig(**train_values, seed=args.seed, progress=not args.no_progress)
        if args.steps is not None:
            train_config.steps = args.steps
        train_config.max_minutes = args.max_minutes
        if args.val_every is not None:
            train_config.val_every = args.val_every
        if args.val_minutes is not None:
            train_config.val_minutes = args.val_minutes
        scene = load_dataset(args.data, args.downscale, args.strict)
        info = RunInfo(method, model_config, train_config, args.data.resolve(), args.downscale,
                       method.normalize(scene))
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = args.out or Path("runs") / f"{args.data.resolve().name}-{method.name}-{stamp}"
        run_dir.mkdir(parents=True, exist_ok=True)
        write_run_config(run_dir, info)
    scene = apply_normalization(load_dataset(info.data, info.downscale, args.strict), info.normalization)
    torch.manual_seed(info.train_config.seed)  # the initial weights follow --seed
    task = info.method.build(scene, info.model_config, device)
    from ngpkit.viewer.server import FairLock

    lock = FairLock() if args.view else None  # the viewer renders between steps
    trainer = Trainer(task, info.train_config, run_dir, step_lock=lock)
    if args.resume is not None:
        trainer.resume()
        write_run_config(run_dir, info)
    server = None
    if args.view:
        from ngpkit.commands.view import start_viewer

        server = start_viewer(task, scene, args.host, args.port, lock, Path(run_dir).resolve().name, info.method.name)
    print(f"run: {run_dir}  method: {info.method.name}  views: {len(task.scene.splits['train'])} train")
    summary = trainer.fit()
    if summary:
        shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items())
        print(f"done: {shown}")
        from ngpkit.report import write_report

        print(f"report: {write_report(run_dir)}")
    if server is not None:
        from ngpkit.commands.view import wait_until_interrupted

        wait_until_interrupted(server)
    return 0
