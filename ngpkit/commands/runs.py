"""`ngp runs DIR`: list the runs below a folder as a table (method, data, steps, time, metrics)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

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
            "steps": final.get("step"), "minutes": None if seconds is None else seconds / 60.0,
            "psnr": final.get("psnr"), "val_split": final.get("split"),
            "eval_split": ev[split].get("label", split) if split else None, "eval_psnr": mean.get("psnr"),
            "ssim": mean.get("ssim"), "lpips": mean.get("lpips"), "finished": s["finished"],
        })
    return rows


def format_table(rows: list[dict]) -> str:
    def f(value, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    header = ["run", "method", "data", "steps", "minutes", "val PSNR", "val on", "eval", "PSNR", "SSIM", "LPIPS"]
    body = []
    for r in rows:
        if "error" in r:
            body.append([r["name"], "?", r["error"]] + [""] * (len(header) - 3))
            continue
        steps = f(r["steps"], "d") + ("" if r["finished"] else "*")
        body.append([r["name"], r["method"], r["data"] or "-", steps, f(r["minutes"], ".1f"), f(r["psnr"], ".2f"),
                     r["val_split"] or "-", r["eval_split"] or "-", f(r["eval_psnr"], ".2f"), f(r["ssim"], ".4f"),
                     f(r["lpips"], ".4f")])
    widths = [max(len(str(row[i])) for row in [header] + body) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in [header] + body]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def register(subparsers) -> None:
    p = subparsers.add_parser("runs", help="list the runs below a folder",
                              description="Table of the runs below DIR: method, data, steps, training minutes, "
                                          "final validation PSNR, and PSNR/SSIM/LPIPS from `ngp eval` when run "
                                          "(* after steps: not finished).")
    p.add_argument("dir", type=Path, nargs="?", default=Path("runs"), help="folder to search (default runs/)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rows = run_rows(args.dir)
    if args.json:
        print(json.dumps(rows, indent=2))
    elif not rows:
        print(f"no runs below {args.dir}")
    else:
        print(format_table(rows))
    return 0
