"""`ngp eval`: score a trained radiance run on held-out views (PSNR, SSIM, LPIPS) by the
evaluation protocol (docs/design.md, "Evaluation protocol"), and add the result to the run's
records (RUN/evaluations.json, report.md, report.json). The work is `ngpkit.report.evaluate_run`."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import (
    add_device,
    add_json,
    add_render_settings,
    check_device,
    json_or_text,
    print_json,
    reject,
    render_settings,
)
from ngpkit.commands.parallel import add_nproc, start


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a run on held-out views",
                              description="Render a split's views, write them beside ground truth (and a labelled "
                                          "ground truth / ours / depth comparison per view), report per-view and "
                                          "mean PSNR, SSIM and LPIPS (AlexNet), and add the result to the run's "
                                          "report.md and report.json.")
    p.add_argument("run", type=Path, help="run directory")
    p.add_argument("--data", type=Path, help="another copy of the same scene, e.g. after the dataset moved (reuses "
                                             "the run's normalisation; default: the run's dataset)")
    p.add_argument("--split", default="auto",
                   help="split to evaluate (default auto: test, else val; without either the training views, "
                        "labelled so)")
    p.add_argument("--strict", action="store_true", help="with --split auto: fail instead of scoring training "
                                                         "views when the scene has no held-out split")
    p.add_argument("--every", type=int, default=1, help="evaluate every K-th view of the split (default 1)")
    p.add_argument("--out", type=Path, help="folder for the renders, comparisons and metrics.json, not a run "
                                            "directory (default RUN/eval_<split>, with --set: "
                                            "RUN/eval_<split>_<the settings' values>)")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    add_render_settings(p)
    add_json(p)
    add_device(p)
    add_nproc(p, "views")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.lpips import lpips_available
    from ngpkit.report import eval_dir, evaluate_run

    if args.split != "auto":
        reject(args, ["strict"], f"only applies to --split auto (--split {args.split} never falls back to training "
                                 "views)")
    check_device(args.device)
    launched, comm = start(args, ["eval"])
    if launched is not None:
        return launched
    with json_or_text(args.json):  # with --json, what is printed here goes to stderr
        result = evaluate_run(args.run, args.split, args.every, args.data, args.out, not args.no_lpips, args.strict,
                              args.device, render_settings(args), comm=comm)
        if not result:  # a worker other than rank 0 (--nproc, torchrun): rank 0 prints and writes
            return 0
        show(result, with_lpips=not args.no_lpips and lpips_available(), asked_lpips=not args.no_lpips)
        out_dir = args.out or eval_dir(args.run, result["split"], result.get("render_settings"))
        print(f"renders and comparisons: {out_dir}; report: {args.run / 'report.md'}")
    if args.json:
        print_json(result)
    return 0


def show(result: dict, with_lpips: bool, asked_lpips: bool) -> None:
    """The per-view and mean figures as text."""
    def shown(value, missing: str = "n/a") -> str:
        return missing if value is None else f"{value:.4f}"

    def near(value) -> str:  # the floater report, where the method gives one
        return "" if value is None else f"  near weight {100 * value:4.1f} %"

    for v in result["views"]:
        print(f"{v['name']:<32} PSNR {v['psnr']:6.2f}  SSIM {shown(v['ssim'])}  LPIPS {shown(v['lpips'])}"
              f"{near(v.get('near_weight'))}")
    m = result["mean"]
    print(f"mean over {len(result['views'])} views ({result['label']}): PSNR {m['psnr']:.2f}  SSIM {shown(m['ssim'])}  "
          f"LPIPS {shown(m['lpips'], 'unavailable')}{near(m.get('near_weight'))}")
    if result.get("step") is not None:
        print(f"scored the checkpoint of step {result['step']:,}")
    if m.get("near_weight") is not None:
        print("near weight: the share of the rendered weight closer than a tenth of each view's depth range "
              "(fog or floaters in front of the camera when it is large)")
    if m["ssim"] is None:
        print("SSIM skipped: its 11x11 window needs views of at least 11 pixels on each side.")
    if not with_lpips and asked_lpips:
        print("LPIPS unavailable: its AlexNet weights were not found (see README, 'LPIPS').")
    elif with_lpips and m["lpips"] is None:
        print("LPIPS skipped: AlexNet needs views of at least 31 pixels on each side.")
