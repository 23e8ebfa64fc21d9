"""`ngp bench paper CLAIM`: the papers' claims measured beside their published values
(ngpkit.bench.paper; docs/paper-claims.md). Options a claim would ignore are errors."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.errors import NgpError

CLAIMS = ("nerf-ablations", "ngp-time-table", "ngp-table-size", "gigapixel")
OUT_HELP = ("folder of the tables (CLAIM.md), results (CLAIM.json), plots (CLAIM.png) and finished cells "
            "(cells/); a second run with the same settings reruns nothing")


def add_paper_parser(targets) -> None:
    """`ngp bench paper {nerf-ablations, ngp-time-table, ngp-table-size, gigapixel}` under `ngp bench`."""
    paper = targets.add_parser("paper", help="the papers' claims, measured beside their published values",
                               description="Measure a claim of the NeRF or Instant-NGP paper on this machine and "
                                           "write its table (ours beside the paper's values) and plot. Resumable: "
                                           "finished runs are kept in OUT/cells and not run again.")
    claims = paper.add_subparsers(dest="claim", required=True, metavar="{" + ",".join(CLAIMS) + "}")

    p = claims.add_parser("nerf-ablations", help="NeRF's Table 2: the nine ablation rows at a CPU scale",
                          description="The nine rows of NeRF's Table 2 on one Blender scene at a downscale, the same "
                                      "training time per row, scored on held-out views; Spearman's rho between our "
                                      "PSNR column and the paper's.")
    p.add_argument("--scene", type=Path, required=True, help="a Blender-format scene, e.g. nerf_synthetic/lego")
    p.add_argument("--max-minutes", dest="minutes", type=float, default=2.5, help="training time per row (wall clock)")
    p.add_argument("--preset", default="cpu-small", help="NeRF preset the rows start from")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS (PSNR and SSIM only)")
    _radiance_options(p, 8, "100x100", 3, 4)
    p.set_defaults(func=run_nerf_ablations)

    p = claims.add_parser("ngp-time-table", help="Instant-NGP's Table 2: hash against frequency encoding over time",
                          description="Instant-NGP with the hash encoding and with the frequency encoding and the "
                                      "paper's larger MLPs, validated at the paper's training times (1 s, 5 s, 15 s, "
                                      "1 min, 5 min, or --train-minutes) in one run each; the speed-up of hash over "
                                      "frequency at equal PSNR.")
    p.add_argument("--scene", type=Path, action="append", required=True,
                   help="a Blender-format scene (repeatable: one table each)")
    p.add_argument("--train-minutes", dest="minutes", default=None, metavar="M,M,M,M,M",
                   help="our training times (the steps alone; the runs have no wall-clock limit) for the paper's 1 s, "
                        "5 s, 15 s, 1 min and 5 min, in minutes (default: the paper's own)")
    _radiance_options(p, 4, "200x200", 5, 4)
    p.set_defaults(func=run_time_table)

    p = claims.add_parser("ngp-table-size", help="Instant-NGP's Figure 4: quality, speed and memory against T",
                          description="One run per hash-table size T for the image, SDF and NeRF tasks (those "
                                      "whose data is given): quality against training time, throughput, parameter "
                                      "bytes and peak RSS per T.")
    p.add_argument("--image", type=Path, help="image to fit, e.g. albert.exr")
    p.add_argument("--mesh", type=Path, help="mesh to fit as an SDF, e.g. bunny.obj")
    p.add_argument("--scene", type=Path, help="Blender-format scene for Instant-NGP, e.g. nerf_synthetic/lego")
    p.add_argument("--log2-T", default="14,16,18,20,22", metavar="K,K,...", help="hash-table sizes, log2")
    p.add_argument("--max-minutes", dest="minutes", type=float, default=1.0, help="training time per run (wall clock)")
    p.add_argument("--downscale", type=_positive, default=None, help="with --scene: image downscale (default 4)")
    p.add_argument("--val-views", type=_positive, default=None, help="with --scene: validation views (default 3)")
    p.add_argument("--eval-every", type=_positive, default=None,
                   help="with --scene: score every k-th held-out view at the end (default 10)")
    p.add_argument("--out", type=Path, default=Path("paper-claims"), help=OUT_HELP)
    p.set_defaults(func=run_table_size)

    p = claims.add_parser("gigapixel", help="Instant-NGP's Figure 6: one gigapixel image at three table sizes",
                          description="Fit the generated gigapixel image (or --image) once per hash-table size of "
                                      "the paper's Figure 6, streamed from its tile cache; PSNR over fixed crops, "
                                      "parameters and peak RSS per T.")
    p.add_argument("--image", type=Path, help="a large image of your own (TIFF or .npy read band by band); default: "
                                              "the generated one")
    p.add_argument("--size", type=_positive, default=None,
                   help="side of the generated image in pixels (default 32768; not with --image)")
    p.add_argument("--work", type=Path, default=None,
                   help="folder for the generated image and the tile cache (default: OUT/gigapixel-data)")
    p.add_argument("--log2-T", default="12,17,22", metavar="K,K,...", help="hash-table sizes, log2")
    p.add_argument("--max-minutes", dest="minutes", type=float, default=5.0, help="training time per run (wall clock)")
    p.add_argument("--crops", type=_positive, default=64, help="fixed random 256x256 crops scored")
    p.add_argument("--out", type=Path, default=Path("paper-claims"), help=OUT_HELP)
    p.set_defaults(func=run_gigapixel)


def _radiance_options(p: argparse.ArgumentParser, downscale: int, lego: str, val_views: int, eval_every: int) -> None:
    """--downscale, --val-views, --eval-every and --out of the claims on a Blender scene."""
    p.add_argument("--downscale", type=_positive, default=downscale, help=f"image downscale ({downscale}: lego at {lego})")
    p.add_argument("--val-views", type=_positive, default=val_views, help="held-out views of the runs' validation")
    p.add_argument("--eval-every", type=_positive, default=eval_every,
                   help="the evaluation protocol at the end scores every k-th held-out view")
    p.add_argument("--out", type=Path, default=Path("paper-claims"), help=OUT_HELP)


def _positive(text: str) -> int:
    from ngpkit.commands.common import positive_int

    return positive_int(text)


def _minutes(value: float, option: str = "--max-minutes") -> float:
    if not value > 0:
        raise NgpError(f"{option} must be positive, got {value:g}")
    return value


def _numbers(text: str, option: str, kind=float) -> list:
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise NgpError(f"{option} expects comma-separated {'integers' if kind is int else 'numbers'}, got "
                       f"'{text}'") from None
    if not values:
        raise NgpError(f"{option}: no value given")
    return values


def _log2_T(text: str) -> list[int]:
    values = _numbers(text, "--log2-T", int)
    bad = [v for v in values if not 1 <= v <= 30]
    if bad:
        raise NgpError(f"--log2-T {bad[0]}: a hash-table size must be 2^1 to 2^30")
    if len(set(values)) != len(values):
        raise NgpError(f"--log2-T {text}: a size is given twice")
    return sorted(values)


def _existing(path: Path, option: str, kind: str) -> Path:
    if kind == "folder" and not path.is_dir():
        raise NgpError(f"{option} {path}: no such folder")
    if kind == "file" and not path.is_file():
        raise NgpError(f"{option} {path}: no such file")
    return path


def _print_table(summary: dict) -> int:
    print(Path(summary["outputs"]["markdown"]).read_text())
    print(f"written: {', '.join(summary['outputs'].values())}")
    return 0


def run_nerf_ablations(args: argparse.Namespace) -> int:
    from ngpkit.bench.paper.nerf_ablations import AblationSettings, run_ablations

    settings = AblationSettings(_existing(args.scene, "--scene", "folder"), _minutes(args.minutes), args.downscale,
                                args.preset, args.eval_every, args.val_views, not args.no_lpips)
    return _print_table(run_ablations(settings, args.out))


def run_time_table(args: argparse.Namespace) -> int:
    from ngpkit.bench.paper.time_table import TimeTableSettings
    from ngpkit.bench.paper.time_table import run_time_table as run
    from ngpkit.bench.paper.values import paper_budgets

    scenes = [_existing(p, "--scene", "folder") for p in args.scene]
    names = [p.name for p in scenes]
    if len(set(names)) != len(names):
        raise NgpError(f"--scene: two scenes are named {sorted(n for n in names if names.count(n) > 1)[0]}")
    settings = TimeTableSettings(scenes, downscale=args.downscale, val_views=args.val_views,
                                 eval_every=args.eval_every)
    if args.minutes is not None:
        minutes = [_minutes(m, "--train-minutes") for m in _numbers(args.minutes, "--train-minutes")]
        if len(minutes) != len(paper_budgets()) or minutes != sorted(minutes):
            raise NgpError(f"--train-minutes {args.minutes}: give {len(paper_budgets())} rising training times, one for "
                           "each of the paper's 1 s, 5 s, 15 s, 1 min and 5 min")
        settings.minutes = minutes
    return _print_table(run(settings, args.out))


def run_table_size(args: argparse.Namespace) -> int:
    from ngpkit.bench.paper.table_size import TableSizeSettings
    from ngpkit.bench.paper.table_size import run_table_size as run
    from ngpkit.commands.common import reject

    if args.image is None and args.mesh is None and args.scene is None:
        raise NgpError("give the data of at least one task: --image (e.g. albert.exr), --mesh (bunny.obj), "
                       "--scene (lego)")
    if args.scene is None:
        reject(args, ["downscale", "val_views", "eval_every"], "these set the NeRF task, which runs only with --scene")
    settings = TableSizeSettings(
        image=None if args.image is None else _existing(args.image, "--image", "file"),
        mesh=None if args.mesh is None else _existing(args.mesh, "--mesh", "file"),
        scene=None if args.scene is None else _existing(args.scene, "--scene", "folder"),
        log2_T=_log2_T(args.log2_T), minutes=_minutes(args.minutes))
    for name in ("downscale", "val_views", "eval_every"):
        if getattr(args, name) is not None:
            setattr(settings, name, getattr(args, name))
    return _print_table(run(settings, args.out))


def run_gigapixel(args: argparse.Namespace) -> int:
    from ngpkit.bench.paper.gigapixel import GigapixelSettings
    from ngpkit.bench.paper.gigapixel import run_gigapixel as run
    from ngpkit.commands.common import reject

    if args.image is not None:
        reject(args, ["size"], "--size sizes the generated image; with --image it would be ignored")
        _existing(args.image, "--image", "file")
    settings = GigapixelSettings(args.work if args.work is not None else args.out / "gigapixel-data", args.image,
                                 minutes=_minutes(args.minutes), crops=args.crops, log2_T=_log2_T(args.log2_T))
    if args.size is not None:
        if args.size < 64:
            raise NgpError(f"--size {args.size}: the generated image needs at least 64 pixels a side")
        settings.size = args.size
    return _print_table(run(settings, args.out))
