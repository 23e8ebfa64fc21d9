"""`ngp bench ngp DATA`: reference vs native step speed on the same batch, peak memory, and
validation PSNR after fixed training budgets (optionally swept over a config field).
`ngp bench frames RUN`: a trained run's frame time and PSNR by render-time setting.
`ngp bench paper CLAIM`: the papers' claims beside their published values (commands/bench_paper.py).
Everything is measured side by side in one process, so ratios are meaningful on a noisy machine;
both say what else ran and whether the machine's speed held (`ngpkit.bench.machine`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ngpkit.commands.bench_paper import add_paper_parser
from ngpkit.commands.common import add_json, add_render_settings, json_or_text, print_json, render_settings
from ngpkit.errors import NgpError


def register(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="benchmark a method's training, a trained run's frames, or a paper's "
                                                "claims", description="Benchmarks, measured side by side.")
    targets = bench.add_subparsers(dest="target", required=True, metavar="{ngp,frames,paper}")
    p = targets.add_parser("ngp",
                           help="Instant-NGP training: kernel paths, memory, PSNR vs time",
                           description="Benchmark Instant-NGP on a dataset: reference vs native step speed on "
                                       "the same batch, peak memory, and PSNR after fixed training budgets.")
    p.set_defaults(method="ngp")
    p.add_argument("data", type=Path, help="dataset folder")
    p.add_argument("--max-minutes", default=None, metavar="M,M,...",
                   help="comma-separated training budgets in minutes for the PSNR curve (default 1,2,5,10)")
    p.add_argument("--steps", default=None, metavar="N,N,...",
                   help="comma-separated step counts for the curve instead, e.g. 500,2000 (compare with the paper "
                        "per step: use --set rays.target_samples=262144 for its batch)")
    p.add_argument("--profile", action="store_true", help="also print where the time of a training step goes")
    p.add_argument("--sweep", help="a config field to sweep, e.g. model.log2_T or model.encoding")
    p.add_argument("--values", help="sweep values, e.g. 14,16,19 or hash,dense,frequency")
    p.add_argument("--downscale", type=int, default=1, help="image downscale factor")
    p.add_argument("--val-views", type=int, default=3, help="validation views per PSNR point")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions of each path")
    p.add_argument("--skip-reference", action="store_true", help="time only the native path")
    add_json(p)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.set_defaults(func=run)

    f = targets.add_parser("frames",
                           help="a trained run's frame time and PSNR by render-time sample counts",
                           description="Render views of a trained NeRF / Instant-NGP run with each variant of "
                                       "the render-time settings, interleaved in one process, and report the "
                                       "median and fastest seconds per frame, the ratio to the first variant "
                                       "and the PSNR against the views' images.")
    f.add_argument("run", type=Path, help="run directory")
    f.add_argument("--data", type=Path, help="the dataset, if it moved since training (the images are needed)")
    f.add_argument("--split", default="test", help="split whose views to render")
    f.add_argument("--views", default="0", help="positions in the split, e.g. 0,3,5")
    f.add_argument("--repeats", type=int, default=3, help="rounds: renders of each view per variant")
    f.add_argument("--samples", action="append", default=None, metavar="P1,P2/K",
                   help="a variant: each proposal network's samples per ray and the field's, e.g. 32,16/16, or "
                        "'trained' (repeatable; default: trained only)")
    add_render_settings(f)
    add_json(f)
    f.set_defaults(func=run_frames)
    add_paper_parser(targets)


def run_frames(args: argparse.Namespace) -> int:
    from ngpkit.bench.frames import bench_frames, format_frames, parse_samples
    from ngpkit.bench.machine import MachineWatch
    from ngpkit.commands.render import parse_views, select_views

    variants = [parse_samples(text) for text in (args.samples or ["trained"])]
    positions = parse_views(args.views)
    with json_or_text(args.json), MachineWatch() as watch:
        result = bench_frames(args.run, args.data, variants, args.split, positions, args.repeats,
                              render_settings(args), lambda split, name, views: select_views(split, name, views, 1))
    result["machine"] = watch.report.as_dict()
    if args.json:
        print_json(result)
    else:
        print(format_frames(result))
        print(watch.report.summary())
    return 0


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def run(args: argparse.Namespace) -> int:
    from ngpkit.bench.machine import MachineWatch
    from ngpkit.bench.ngp import bench_ngp
    from ngpkit.tasks import build_config, get_method
    from ngpkit.tasks.config import parse_set, resolve_key

    method = get_method(args.method)
    if args.steps is not None and args.max_minutes is not None:
        raise NgpError("give --max-minutes or --steps, not both")
    by, text = ("steps", args.steps) if args.steps is not None else ("minutes", args.max_minutes or "1,2,5,10")
    try:
        budgets = sorted(float(v) for v in text.split(","))
    except ValueError:
        raise NgpError(f"--{'steps' if by == 'steps' else 'max-minutes'} expects comma-separated numbers, "
                       f"got '{text}'") from None
    if (args.sweep is None) != (args.values is None):
        raise NgpError("--sweep and --values go together")
    overrides = {"data.downscale": args.downscale, **parse_set(args.set)}
    sweep, values = None, None
    if args.sweep:
        # against the --set overrides: a key of a chosen section (sampler=grid) is known only then
        sweep = resolve_key(build_config(method, overrides=overrides), args.sweep)
        values = [_value(v) for v in args.values.split(",")]
    with json_or_text(args.json):  # the figures as text as they come; with --json on stderr
        with MachineWatch() as watch:
            results = bench_ngp(method, args.data, budgets, overrides, sweep, values, args.val_views, args.repeats,
                                args.skip_reference, by=by, profile=args.profile)
        results["machine"] = watch.report.as_dict()
        print(watch.report.summary(), flush=True)
    if args.json:
        print_json(results)
    return 0
