"""Run reports: RUN/report.md and RUN/report.json with the dataset, method, config, steps, time,
final metrics, the evaluation protocol, PSNR-vs-time and loss plots, and validation renders
beside ground truth.

Everything comes from files the run already holds (config.json, metrics.json(l), val/ renders,
eval_<split>/metrics.json from `ngp eval`); `render_views` > 0 renders fresh validation views
with the trained model instead of reusing the images the Trainer wrote.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ngpkit import runlock
from ngpkit.errors import NgpError, RunError
from ngpkit.evaluation import PROTOCOL, views_named
from ngpkit.runio import CHECKPOINT, atomic_write_text, read_json, write_json

if TYPE_CHECKING:
    from ngpkit.distributed import Comm

REPORT_DIR = "report"


def read_metrics_lines(run_dir: Path) -> list[dict]:
    """The records of RUN/metrics.jsonl (train and val lines); a torn last line is skipped."""
    path = Path(run_dir) / "metrics.jsonl"
    records = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


EVALUATIONS = "evaluations.json"  # what `ngp eval` measured, one entry per split (the latest)


def record_evaluation(run_dir: Path, result: dict, out_dir: Path, data: str | None, every: int) -> dict:
    """Add an `ngp eval` result to RUN/evaluations.json (replacing an earlier one of that split);
    returns the entry: split, label, the checkpoint's step, views, every, mean, the data and folder,
    the date."""
    import time

    settings = result.get("render_settings") or {}
    shown = ", ".join(f"{key}={value}" for key, value in settings.items())
    entry = {"split": result["split"], "label": result["label"] + (f" ({shown})" if shown else ""),
             "step": result.get("step"),
             "held_out": result["held_out"], "views": len(result["views"]), "every": every, "mean": result["mean"],
             "data": data, "out": str(out_dir), "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    if settings:
        entry["render_settings"] = settings
    path = Path(run_dir) / EVALUATIONS
    try:
        recorded = read_json(path) if path.is_file() else {}
    except RunError:
        recorded = {}
    recorded = recorded if isinstance(recorded, dict) else {}
    recorded[result["split"] + (f" ({shown})" if shown else "")] = entry  # a preview never replaces the full figure
    write_json(path, recorded)
    return entry


def eval_dir(run_dir: Path, split: str, render_settings: dict | None = None) -> Path:
    """`ngp eval`'s default folder: RUN/eval_<split>, with the render settings' values in its name
    (RUN/eval_test_samples_per_ray16) so that a preview does not overwrite the full evaluation."""
    tag = "".join(f"_{key.split('.')[-1].removeprefix('render_')}"
                  f"{'-'.join(map(str, value)) if isinstance(value, (list, tuple)) else value}"
                  for key, value in sorted((render_settings or {}).items()))
    return Path(run_dir) / f"eval_{split}{tag}"


def checkpoint_step(run_dir: Path) -> int | None:
    """The step of RUN's checkpoint, read without loading its tensors (memory-mapped)."""
    import torch

    try:
        step = torch.load(Path(run_dir) / CHECKPOINT, map_location="cpu", weights_only=True, mmap=True).get("step")
    except Exception:  # the checkpoint was read whole a moment ago (open_run); a figure for the record only
        return None
    return int(step) if isinstance(step, (int, float)) else None


def check_eval_out(run_dir: Path, out_dir: Path) -> None:
    """`ngp eval --out` must not be a run directory: its metrics.json would replace the run's
    training summary (RUN/metrics.json)."""
    from ngpkit.runs import is_run

    itself = Path(out_dir).resolve() == Path(run_dir).resolve()
    if itself or is_run(out_dir):
        what = "the run directory itself" if itself else "another run's directory"
        raise NgpError(f"--out {out_dir}: {what}; eval's metrics.json would replace the run's training summary "
                       f"there; give a folder of its own (default {eval_dir(run_dir, 'SPLIT')})")


def evaluate_run(run_dir: Path, split: str = "auto", every: int = 1, data: Path | None = None,
                 out_dir: Path | None = None, with_lpips: bool = True, strict: bool = False,
                 device: str = "cpu", render_settings: dict | None = None, comm: Comm | None = None) -> dict:
    """`ngp eval` as a function: score a radiance run by the evaluation protocol on `split` (auto:
    test, else val, else the training views, labelled so unless `strict`), write the renders,
    comparisons and metrics.json to `out_dir` (default `eval_dir`), record the result in
    RUN/evaluations.json and refresh the report. Returns the result (`ngpkit.evaluation`), with the
    `render_settings` it was rendered with (`ngpkit.runs.open_run`) under "render_settings".
    `comm`: data-parallel workers share the views (`ngpkit.distributed`; default one process).
    The run's lock is held throughout (`ngpkit.runlock`), so the step recorded with the result is
    the one of the checkpoint scored."""
    if every < 1:
        raise NgpError(f"--every must be at least 1, got {every}")
    run_dir = Path(run_dir)
    if out_dir is not None:
        check_eval_out(run_dir, Path(out_dir))
    main = comm is None or comm.is_main  # rank 0 alone writes
    with runlock.acquire(run_dir, "ngp eval") if main and run_dir.is_dir() else contextlib.nullcontext():
        return _evaluated(run_dir, split, every, data, out_dir, with_lpips, strict, device, render_settings, comm)


def _evaluated(run_dir: Path, split: str, every: int, data: Path | None, out_dir: Path | None, with_lpips: bool,
               strict: bool, device: str, render_settings: dict | None, comm: Comm | None) -> dict:
    from ngpkit.evaluation import HeldOut, evaluate_views, held_out
    from ngpkit.lpips import lpips_available
    from ngpkit.progress import phase
    from ngpkit.runs import open_run

    opened = open_run(run_dir, data, device, render_settings=render_settings)
    step = checkpoint_step(run_dir)  # the weights just loaded: no trainer writes a new one while the lock is held
    if opened.info.method.family != "radiance":
        raise NgpError(f"{run_dir}: `ngp eval` scores radiance fields; this is a {opened.info.method.name} run "
                       f"(see `ngp {opened.info.method.name} --help`)")
    scene = opened.scene
    views = held_out(scene, split, preference=("test", "val"), strict=strict)
    if not views.honest:
        print(f"note: {scene.root} has no test or val split: scoring TRAINING views (labelled 'training views'; "
              "--strict refuses)")
    views = HeldOut(views.split, views.indices[::every])
    render_settings = opened.render_settings
    out_dir = Path(out_dir) if out_dir is not None else eval_dir(run_dir, views.split, render_settings)
    with phase(f"rendering and scoring {len(views.indices)} {views_named(views.label)}"):
        result = evaluate_views(opened.task, scene, views, out_dir, with_lpips=with_lpips and lpips_available(),
                                comm=comm)
    if result is None:  # a data-parallel worker other than rank 0: its views went to rank 0
        return {}
    result["step"] = step
    if render_settings:
        result["render_settings"] = render_settings
    write_json(out_dir / "metrics.json", result)
    record_evaluation(run_dir, result, out_dir, str(scene.root), every)
    write_report(run_dir, fresh=False)
    return result


def read_evaluations(run_dir: Path) -> dict[str, dict]:
    """split -> {"mean", "views", "label", ...} of `ngp eval`: RUN/evaluations.json, and for older
    runs RUN/eval_<split>/metrics.json."""
    out: dict[str, dict] = {}
    for path in sorted(Path(run_dir).glob("eval_*/metrics.json")):
        try:
            data = json.loads(path.read_text())
            split = data.get("split", path.parent.name[5:])
            out[split] = {"mean": data["mean"], "views": len(data.get("views", [])), "label": data.get("label", split),
                          "step": data.get("step")}
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    try:
        recorded = read_json(Path(run_dir) / EVALUATIONS) if (Path(run_dir) / EVALUATIONS).is_file() else {}
    except RunError:
        recorded = {}
    if isinstance(recorded, dict):
        out.update({k: v for k, v in recorded.items() if isinstance(v, dict) and "mean" in v})
    return out


def run_summary(run_dir: Path) -> dict:
    """Method, data, steps, time and final metrics of a run (what `ngp runs` lists)."""
    run_dir = Path(run_dir)
    config = read_json(run_dir / "config.json")
    if not isinstance(config, dict) or "method" not in config or not isinstance(config.get("config"), dict):
        raise RunError(f"{run_dir / 'config.json'}: not a run config (no 'method' and 'config')")
    data = config["config"].get("data", {})
    final, finished, started = {}, False, True
    if (run_dir / "metrics.json").is_file():
        final = dict(read_json(run_dir / "metrics.json").get("final", {}))
        finished = True
    else:  # interrupted or still training: the last logged line
        lines = read_metrics_lines(run_dir)
        if lines:
            last = lines[-1]
            vals = [r for r in lines if r.get("kind") == "val"]
            final = {"step": last.get("step"), "train_seconds": last.get("train_seconds")}
            if vals:
                final.update({k: v for k, v in vals[-1].items() if k not in ("kind", "step", "train_seconds")})
        started = bool(lines) or (run_dir / "checkpoint.pt").is_file()
    env = config.get("environment") if isinstance(config.get("environment"), dict) else {}
    date = env.get("started") or time.strftime("%Y-%m-%d %H:%M:%S", time.localtime((run_dir / "config.json").stat().st_mtime))
    return {
        "run": str(run_dir),
        "method": config["method"],
        "preset": config.get("preset"),
        "data": data.get("path"),
        "downscale": data.get("downscale", 1),
        "date": date,
        "resolution": env.get("resolution"),
        "environment": env,
        "status": "finished" if finished else ("stopped" if started else "failed start"),
        "finished": finished,
        "final": final,
        "evaluations": read_evaluations(run_dir),
    }


# --- plots ------------------------------------------------------------------------------------


def _plot_psnr(records: list[dict], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    val = [r for r in records if r.get("kind") == "val" and r.get("psnr") is not None]
    train = [r for r in records if r.get("kind") == "train" and r.get("psnr") is not None]
    if not val and not train:
        return False
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if train:
        ax.plot([r["train_seconds"] for r in train], [r["psnr"] for r in train], lw=0.8, alpha=0.6,
                label="training batch")
    if val:
        ax.plot([r["train_seconds"] for r in val], [r["psnr"] for r in val], "o-", label="validation views")
    ax.set_xlabel("training time (s)")
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    _save_fig(fig, path)
    return True


def _plot_loss(records: list[dict], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [r for r in records if r.get("kind") == "train" and r.get("loss") is not None]
    if not train:
        return False
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot([r["step"] for r in train], [r["loss"] for r in train], lw=1.0)
    if all(r["loss"] > 0 for r in train):
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save_fig(fig, path)
    return True


def _save_fig(fig, path: Path) -> None:
    import io

    import matplotlib.pyplot as plt

    from ngpkit.runio import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


# --- validation renders -----------------------------------------------------------------------


def _trainer_val_images(run_dir: Path, rows: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, render, ground truth) from the Trainer's RUN/val/step_*/ images (each is render | GT
    side by side): one view at up to `rows` validation steps, evenly spaced, ending at the last."""
    from PIL import Image

    steps = sorted(p for p in (Path(run_dir) / "val").glob("step_*") if p.is_dir() and any(p.glob("*.png")))
    if not steps:
        return []
    picks = sorted({int(round(i)) for i in np.linspace(0, len(steps) - 1, min(rows, len(steps)))})
    out = []
    for i in picks:
        png = sorted(steps[i].glob("*.png"))[0]
        img = np.asarray(Image.open(png).convert("RGB"), dtype=np.float32) / 255.0
        half = img.shape[1] // 2
        out.append((f"{png.stem}, step {int(steps[i].name[5:])}", img[:, :half], img[:, half:]))
    return out


def _fresh_val_images(run_dir: Path, count: int, device: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    from ngpkit.evaluation import held_out, pick_views
    from ngpkit.runs import open_run

    opened = open_run(run_dir, device=device)
    if opened.info.method.family != "radiance":
        return []
    task, scene = opened.task, opened.scene
    out = []
    for index in pick_views(held_out(scene), count).indices:
        render = task.render_view(scene, index)["rgb"]
        out.append((scene.names[index], render, scene.image_float(index)))
    return out


def _val_grid(images: list[tuple[str, np.ndarray, np.ndarray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ngpkit.metrics import psnr

    fig, axes = plt.subplots(len(images), 2, figsize=(6, 3 * len(images)), dpi=100, squeeze=False)
    for row, (label, render, gt) in enumerate(images):
        axes[row, 0].imshow(np.clip(gt, 0, 1), interpolation="nearest")
        axes[row, 0].set_title(f"ground truth: {label}", fontsize=8)
        axes[row, 1].imshow(np.clip(render, 0, 1), interpolation="nearest")
        axes[row, 1].set_title(f"ours, {psnr(render, gt):.2f} dB", fontsize=8)
        for ax in axes[row]:
            ax.axis("off")
    fig.tight_layout()
    _save_fig(fig, path)


# --- the report -------------------------------------------------------------------------------


def _fmt(value, digits: int = 4) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def write_report(run_dir: Path, render_views: int = 0, device: str = "cpu", fresh: bool = True) -> Path:
    """Write RUN/report.md, RUN/report.json and RUN/report/*.png; returns the report.md path.

    Validation renders: `render_views` > 0 renders that many val views with the trained model;
    otherwise the Trainer's RUN/val/ images are reused (rendering 3 views if there are none,
    unless not `fresh`: `ngp eval` refreshes the report without rendering again). The run's lock
    is held while it writes (`ngpkit.runlock`: refused while another process trains the run)."""
    run_dir = Path(run_dir)
    with runlock.acquire(run_dir, "ngp report") if run_dir.is_dir() else contextlib.nullcontext():
        return _write_report(run_dir, render_views, device, fresh)


def _write_report(run_dir: Path, render_views: int, device: str, fresh: bool) -> Path:
    summary = run_summary(run_dir)
    config = read_json(run_dir / "config.json")
    records = read_metrics_lines(run_dir)
    history = read_json(run_dir / "metrics.json").get("history", []) if summary["finished"] else \
        [r for r in records if r.get("kind") == "val"]
    plot_dir = run_dir / REPORT_DIR
    plots, notes = {}, []
    if _plot_psnr(records, plot_dir / "psnr_vs_time.png"):
        plots["psnr_vs_time"] = f"{REPORT_DIR}/psnr_vs_time.png"
    else:
        notes.append("no PSNR records in metrics.jsonl: no PSNR-vs-time plot")
    if _plot_loss(records, plot_dir / "loss.png"):
        plots["loss"] = f"{REPORT_DIR}/loss.png"
    else:
        notes.append("no training records in metrics.jsonl: no loss plot")
    images, source = [], ""
    try:
        if render_views <= 0:
            images, source = _trainer_val_images(run_dir, rows=4), "the Trainer's validation renders (RUN/val/)"
        if not images and fresh:
            images = _fresh_val_images(run_dir, render_views if render_views > 0 else 3, device)
            source = "validation views rendered for this report"
        elif not images:
            notes.append("no validation renders in RUN/val/ (`ngpkit.report.write_report(RUN)` renders some)")
    except (NgpError, OSError) as exc:  # a missing dataset or checkpoint must not lose the rest of the report
        notes.append(f"validation renders unavailable: {exc}")
    if images:
        _val_grid(images, plot_dir / "val_grid.png")
        plots["val_grid"] = f"{REPORT_DIR}/val_grid.png"
    final = summary["final"]
    report = {
        "run": run_dir.name,
        "dataset": {"path": summary["data"], "name": Path(str(summary["data"] or "")).name,
                    "downscale": summary["downscale"]},
        "method": config["method"],
        "preset": config.get("preset"),
        "ablations": config.get("ablations", []),
        "config": config["config"],
        "environment": config.get("environment", {}),
        "finished": summary["finished"],
        "status": summary["status"],
        "date": summary["date"],
        "resolution": summary["resolution"],
        "steps": final.get("step"),
        "train_seconds": final.get("train_seconds"),
        "final": final,
        "evaluations": summary["evaluations"],
        "protocol": PROTOCOL,
        "plots": plots,
        "val_renders": source if images else None,
        "val_render_labels": [label for label, _, _ in images],
        "history": history,
        "notes": notes,
    }
    write_json(run_dir / "report.json", report)
    md = _markdown(report)
    atomic_write_text(run_dir / "report.md", md)
    return run_dir / "report.md"


_STATUS = {"finished": "finished", "stopped": "not finished (interrupted or still training)",
           "failed start": "no step recorded (the start failed, or it is still loading)"}


def _eval_step(step, run_steps) -> str:
    """An evaluation's checkpoint step, marked when the run has trained on since it was taken."""
    if step is None:
        return "not recorded"
    if isinstance(run_steps, int) and run_steps > step:
        return f"{step} (the run is now at {run_steps})"
    return str(step)


def _markdown(r: dict) -> str:
    final = r["final"]
    seconds = r["train_seconds"]
    lines = [f"# Run report: {r['run']}", "",
             "| | |", "|---|---|",
             f"| dataset | `{r['dataset']['path']}` (downscale {r['dataset']['downscale']}) |",
             f"| method | {r['method']} |",
             f"| steps | {_fmt(r['steps'])} |",
             f"| training time | {_fmt(seconds)} s" + (f" ({seconds / 60:.1f} min)" if seconds else "") + " |",
             f"| status | {_STATUS.get(r['status'], r['status'])} |",
             f"| started | {r['date']} |",
             f"| image resolution | {r['resolution'] or 'n/a'} |"]
    env = r["environment"]
    run_on = [f"{k} {env[k]}" for k in ("device", "backend", "precision", "threads") if env.get(k) is not None]
    versions = [f"{k} {env[k]}" for k in ("ngpkit", "torch", "python") if env.get(k)]
    if run_on:
        lines.append(f"| ran with | {', '.join(run_on)} |")
    if versions:
        lines.append(f"| versions | {', '.join(versions)} |")
    for key, value in final.items():
        if key not in ("step", "train_seconds"):
            lines.append(f"| final validation {key} | {_fmt(value)} |")
    lines.append("")
    if r["evaluations"]:
        lines += ["## Evaluation (`ngp eval`)", "",
                  "| split | views | PSNR | SSIM | LPIPS | near weight | date | checkpoint step |",
                  "|---|---|---|---|---|---|---|---|"]
        for split, ev in r["evaluations"].items():
            m = ev["mean"]
            views = f"{ev['views']}" + (f" (every {ev['every']})" if ev.get("every", 1) > 1 else "")
            lines.append(f"| {ev.get('label', split)} | {views} | {_fmt(m.get('psnr'))} | {_fmt(m.get('ssim'))} | "
                         f"{_fmt(m.get('lpips'))} | {_fmt(m.get('near_weight'))} | {ev.get('date', 'n/a')} | "
                         f"{_eval_step(ev.get('step'), r['steps'])} |")
        lines.append("")
    lines += ["## Evaluation protocol", "", r["protocol"], ""]
    plots = r["plots"]
    if "psnr_vs_time" in plots or "loss" in plots:
        lines += ["## Training curves", ""]
        if "psnr_vs_time" in plots:
            lines += [f"![PSNR vs training time]({plots['psnr_vs_time']})", ""]
        if "loss" in plots:
            lines += [f"![training loss]({plots['loss']})", ""]
    if "val_grid" in plots:
        lines += ["## Validation views: ground truth (left) and ours (right)", "", f"From {r['val_renders']}.", "",
                  f"![validation renders]({plots['val_grid']})", ""]
    if r["history"]:
        lines += ["## Validation history", "", "| step | time (s) | PSNR |", "|---|---|---|"]
        lines += [f"| {h.get('step')} | {_fmt(h.get('train_seconds'))} | {_fmt(h.get('psnr'))} |" for h in r["history"]]
        lines.append("")
    lines += ["## Configuration", "", "```json", json.dumps(r["config"], indent=2), "```", ""]
    if r["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in r["notes"]] + [""]
    return "\n".join(lines)
