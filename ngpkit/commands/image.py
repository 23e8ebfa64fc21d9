"""`ngp image fit|render`: fit one image with a 2D hash-grid field, render it at any resolution.

A run directory holds config.json (image and loop configs, the source's size), checkpoint.pt,
metrics.json (the Trainer's final/history plus top-level `psnr`, for EXR inputs `psnr_display`
(sRGB-encoded values), and `samples_per_s`),
metrics.jsonl, reconstruction.png (full resolution) and crop_comparison.png
([zoomed reconstruction | original] of a crop).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from ngpkit.errors import NgpError, RunError


def register(subparsers) -> None:
    p = subparsers.add_parser("image", help="fit an image with a hash-grid field (gigapixel task)",
                              description="Image fitting as in Instant-NGP: uv -> RGB with a 2D hash grid.")
    sub = p.add_subparsers(dest="image_command", metavar="ACTION")

    fit = sub.add_parser("fit", help="fit an image (PNG, JPEG, EXR, ...)")
    fit.add_argument("image", type=Path, help="image file (.png .jpg .exr ...)")
    fit.add_argument("--out", type=Path, help="run directory (default: runs/<name>-image-<time>)")
    fit.add_argument("--steps", type=int, help="stop after this many steps (default 100000, or 20000 without --max-minutes)")
    fit.add_argument("--max-minutes", type=float, help="stop after this many minutes of training")
    fit.add_argument("--log2-T", dest="log2_T", type=int, default=22, help="hash table size per level, 2^T (14..24)")
    fit.add_argument("--batch", type=int, default=1 << 16, help="coordinates per step (default 2^16)")
    fit.add_argument("--levels", type=int, default=16, help="number of levels L")
    fit.add_argument("--features", type=int, default=2, help="features per level F")
    fit.add_argument("--n-min", type=int, default=16, help="coarsest resolution")
    fit.add_argument("--n-max", type=int, default=0, help="finest resolution (default: the image's larger side)")
    fit.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate")
    fit.add_argument("--decay-start", type=float, default=0.5,
                     help="fraction of the budget (steps or minutes) after which the lr decays exponentially")
    fit.add_argument("--decay-final", type=float, default=0.1, help="lr factor reached at the end (1: constant)")
    fit.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"], help="MLP matmul precision")
    fit.add_argument("--val-every", type=int, default=0, help="validate (full-image PSNR) every N steps")
    fit.add_argument("--val-minutes", type=float, default=0.25, help="also validate every M training minutes")
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--backend", default="auto", choices=["auto", "torch", "native"], help="kernel backend")
    fit.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    fit.add_argument("--no-progress", action="store_true", help="no progress bar")
    fit.set_defaults(func=run_fit)

    render = sub.add_parser("render", help="render a fitted image at any resolution")
    render.add_argument("run", type=Path, help="run directory of `ngp image fit`")
    render.add_argument("--out", type=Path, required=True, help="output file (.png, .jpg or .exr)")
    render.add_argument("--scale", type=float, default=1.0, help="output size relative to the source image")
    render.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    render.set_defaults(func=run_render)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def run_fit(args: argparse.Namespace) -> int:
    from ngpkit.imageio_utils import read_image, write_png
    from ngpkit.ops import set_backend
    from ngpkit.runio import read_json, write_json
    from ngpkit.tasks.image import ImageConfig, ImageTask, render_image
    from ngpkit.train import TrainConfig, Trainer

    set_backend(args.backend)
    image = read_image(args.image)
    config = ImageConfig(image=str(args.image.resolve()), n_levels=args.levels, n_features=args.features,
                         log2_T=args.log2_T, n_min=args.n_min, n_max=args.n_max, batch=args.batch,
                         precision=args.precision, decay_start=args.decay_start,
                         decay_final=args.decay_final)
    steps = args.steps if args.steps is not None else (100000 if args.max_minutes else 20000)
    train = TrainConfig(steps=steps, max_minutes=args.max_minutes, lr=args.lr, val_every=args.val_every,
                        val_minutes=args.val_minutes, checkpoint_every=0, seed=args.seed,
                        progress=not args.no_progress)
    run_dir = args.out or Path("runs") / f"{args.image.stem}-image-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir.mkdir(parents=True, exist_ok=True)
    task = ImageTask(config, image, args.device)
    source = {"width": image.width, "height": image.height, "channels": image.channels,
              "dtype": str(image.pixels.dtype), "linear": image.linear}
    write_json(run_dir / "config.json", {"kind": "image", "image": config, "train": train, "source": source,
                                         "precision": task.field.mlp.precision})
    print(f"run: {run_dir}  image: {image.width}x{image.height} {source['dtype']}  "
          f"table entries: {task.field.encoding.meta.total_entries:,}  precision: {task.field.mlp.precision}")
    trainer = Trainer(task, train, run_dir)
    summary = trainer.fit()
    if not summary:
        return 130
    samples_per_s = trainer.step * config.batch / max(trainer.train_seconds, 1e-9)
    metrics = read_json(run_dir / "metrics.json")
    metrics.update({"psnr": summary["psnr"], "samples_per_s": samples_per_s, "steps": trainer.step,
                    "train_seconds": trainer.train_seconds})
    if "psnr_display" in summary:
        metrics["psnr_display"] = summary["psnr_display"]
    write_json(run_dir / "metrics.json", metrics)
    write_png(run_dir / "reconstruction.png", render_image(task.field, image.width, image.height, image.linear))
    write_png(run_dir / "crop_comparison.png", task.crop_comparison())
    print(f"done: step {trainer.step}, {trainer.train_seconds:.1f} s training, PSNR {summary['psnr']:.2f} dB, "
          f"{samples_per_s:,.0f} samples/s -> {run_dir}")
    return 0


def load_image_run(run_dir: Path, device: str = "cpu"):
    """(field, ImageConfig, source dict) of a finished or checkpointed image run."""
    from ngpkit.runio import load_checkpoint, read_json
    from ngpkit.tasks.image import ImageConfig, make_field

    cfg = read_json(Path(run_dir) / "config.json")
    if cfg.get("kind") != "image":
        raise RunError(f"{run_dir}: not an image run (config.json kind={cfg.get('kind')!r})")
    try:
        values = dict(cfg["image"])
        values["crop"] = tuple(values.get("crop", ImageConfig.crop))
        names = {f.name for f in dataclasses.fields(ImageConfig)}
        config = ImageConfig(**{k: v for k, v in values.items() if k in names})
        source = cfg["source"]
        width, height = int(source["width"]), int(source["height"])
    except (KeyError, TypeError) as exc:
        raise RunError(f"{Path(run_dir) / 'config.json'}: malformed image run config ({exc})") from exc
    field = make_field(config, width, height)
    state = load_checkpoint(run_dir)
    try:
        field.load_state_dict(state["task"]["field"])
    except (KeyError, RuntimeError) as exc:
        raise RunError(f"{Path(run_dir) / 'checkpoint.pt'}: does not match config.json ({exc})") from exc
    return field.to(device).eval(), config, source


def run_render(args: argparse.Namespace) -> int:
    import numpy as np

    from ngpkit.imageio_utils import write_exr, write_image
    from ngpkit.tasks.image import render_image

    if args.scale <= 0:
        raise NgpError(f"--scale must be positive, got {args.scale}")
    field, config, source = load_image_run(args.run, args.device)
    width = max(1, int(round(source["width"] * args.scale)))
    height = max(1, int(round(source["height"] * args.scale)))
    suffix = args.out.suffix.lower()
    if suffix == ".exr":
        write_exr(args.out, render_image(field, width, height, source["linear"], config.render_chunk, np.float16))
    elif suffix in (".png", ".jpg", ".jpeg"):
        write_image(args.out, render_image(field, width, height, source["linear"], config.render_chunk, np.uint8),
                    linear=source["linear"])
    else:
        raise NgpError(f"{args.out}: unsupported output format '{args.out.suffix}' (use .png, .jpg or .exr)")
    print(f"wrote {args.out} ({width}x{height})")
    return 0
