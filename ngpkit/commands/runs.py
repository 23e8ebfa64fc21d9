"""`ngp runs DIR`: list the runs below a folder as a table (method, data, steps, time, metrics)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ngpkit.commands.common import add_json, print_json
from ngpkit.errors import NgpError
from ngpkit.runs import is_run

_SKIP_DIRS = {"val", "tb", "report"}  # run sub-folders that never hold runs


def find_runs(root: Path) -> list[Path]:
    """Folders below `root` (or `root` itself) holding a run (config.json and frame.json)."""
    root = Path(root)
    if not root.is_dir():
        raise NgpError(f"{root}: no such folder")
    found = []
    for dirpath, dirnames, _files in os.walk(root):
        if is_run(Path(dirpath)):
            found.append(Path(dirpath))
            dirnames[:] = []  # a run's sub-folders are its renders, not further runs
            continue
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d not in _SKIP_DIRS)
    return sorted(found)


def _figure_source(final: dict, method: str) -> str | None:
    """What the final figure was measured on: the split and how many views (or the image / points)."""
    if method == "image":
        return "the image"
    if method == "sdf":
        return "points"
    split = final.get("split")
    if split is None:
        return None
    return f"{split} ({final['views']} views)" if final.get("views") else split


def run_rows(root: Path) -> list[dict]:
    """One summary dict per run below `root` (unreadable runs get an 'error' entry)."""
    from ngpkit.report import run_summary

    rows = []
    for run_dir in find_runs(root):
        name = str(run_dir.relative_to(root)) if run_dir != Path(root) else run_dir.name
        try:
            s = run_summary(run_dir)
        except NgpError as exc:
            rows.append({"name": name, "error": str(exc)})
            continue
        final = s["final"]
        ev = s["evaluations"]
        split = next((k for k in ("test", "val") if k in ev), next(iter(ev), None))
        mean = ev[split]["mean"] if split else {}
        seconds = final.get("train_seconds")
        rows.append({
            "name": name, "method": s["method"], "data": Path(str(s["data"])).name if s["data"] else None,
            "date": s["date"], "resolution": s["resolution"],
            "steps": final.get("step"), "minutes": None if seconds is None else seconds / 60.0,
            "psnr": final.get("psnr"), "val_split": final.get("split"), "val_views": final.get("views"),
            "val_on": _figure_source(final, s["method"]),
            "iou": final.get("iou"), "chamfer": final.get("chamfer"),
            "eval_split": ev[split].get("label", split) if split else None,
            "eval_views": ev[split].get("views") if split else None, "eval_step": ev[split].get("step") if split else None,
            "eval_psnr": mean.get("psnr"),
            "ssim": mean.get("ssim"), "lpips": mean.get("lpips"), "finished": s["finished"], "status": s["status"],
        })
    return rows


def format_table(rows: list[dict]) -> str:
    """The runs as a text table."""
    def f(value, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    header = ["run", "method", "data", "steps", "minutes", "val PSNR", "val on", "eval", "PSNR", "SSIM", "LPIPS",
              "SDF IoU", "res", "date", "status"]
    body = []
    for r in rows:
        if "error" in r:
            body.append([r["name"], "?", r["error"]] + [""] * (len(header) - 3))
            continue
        steps = f(r["steps"], "d") + ("" if r["finished"] or r["steps"] is None else "*")
        evaluated = None if r["eval_split"] is None else f"{r['eval_split']} ({r['eval_views']} views)"
        if evaluated and r["eval_step"] is not None and r["eval_step"] != r["steps"]:  # scored before the run went on
            evaluated = f"{evaluated[:-1]} at step {r['eval_step']})"
        body.append([r["name"], r["method"], r["data"] or "-", steps, f(r["minutes"], ".1f"), f(r["psnr"], ".2f"),
                     r["val_on"] or "-", evaluated or "-", f(r["eval_psnr"], ".2f"), f(r["ssim"], ".4f"),
                     f(r["lpips"], ".4f"), f(r["iou"], ".4f"), r["resolution"] or "-", r["date"] or "-", r["status"]])
    widths = [max(len(str(row[i])) for row in [header] + body) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in [header] + body]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def register(subparsers) -> None:
    p = subparsers.add_parser("runs", help="list the runs below a folder",
                              description="Table of the runs below DIR (radiance, image and SDF runs): method, "
                                          "data, steps, training minutes, the final validation figure and what it "
                                          "was measured on (split and view count), PSNR/SSIM/LPIPS from `ngp "
                                          "eval` with its split and view count, the image resolution, the start "
                                          "date and the status (* after steps: not finished; 'failed start': no "
                                          "step was ever recorded).")
    p.add_argument("dir", type=Path, nargs="?", default=Path("runs"), help="folder to search (default runs/)")
    p.add_argument("--hide-failed", action="store_true", help="leave out runs that never recorded a step")
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rows = run_rows(args.dir)
    if args.hide_failed:
        rows = [r for r in rows if r.get("status") != "failed start"]
    if args.json:
        print_json(rows)
    elif not rows:
        print(f"no runs below {args.dir}")
    else:
        print(format_table(rows))
    return 0
