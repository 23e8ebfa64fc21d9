"""`python -m ngpkit.bench.paper.child`: train and score one cell of a paper claim (its spec as
JSON on stdin, `ngpkit.bench.paper.cells.Cell` plus its run directory) and print its figures as
one JSON line: the validation curve (training seconds against the validation metrics), the final
metrics, steps and throughput, the trainable parameters and their bytes, the peak RSS of training
and of the whole cell, and for radiance fields the evaluation protocol's scores. Errors are one
line `error: ...` on stderr (exit 2); an interrupted cell exits 130.

Training goes through the run pipeline (`ngpkit.runs.start_session`) and the one training loop:
a "minutes" schedule is one `fit()` to the config's own limits (`loop.max_minutes`), a "ladder"
schedule continues the same run in `Trainer.fit()` segments by steps, each ending where the run's
training time reaches the next rung, where the loop's final validation scores it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ngpkit.errors import NgpError
from ngpkit.memory import peak_rss_gb

LADDER_TOLERANCE = 0.03  # a rung is reached within this fraction of its training time


def parameters(task) -> tuple[int, int]:
    """(count, bytes) of the task's trainable parameters."""
    params = [p for group in task.param_groups() for p in group["params"]]
    return sum(p.numel() for p in params), sum(p.numel() * p.element_size() for p in params)


def train_ladder(trainer, rungs: list[float]) -> dict:
    """Continue `trainer` (a run without a time limit) in segments by steps until its training
    time reaches each rung (seconds) in turn; each segment's final validation scores where it
    ends. The steps of a segment come from the speed of the one before (the first is one step).
    Returns the last segment's summary ({} when interrupted)."""
    summary: dict = {"step": trainer.step}
    rate = None  # steps per training second, of the last segment
    for rung in rungs:
        while trainer.train_seconds < rung * (1 - LADDER_TOLERANCE):
            left = rung - trainer.train_seconds
            steps = 1 if rate is None else max(1, round(left * rate))
            before = (trainer.step, trainer.train_seconds)
            trainer.config.steps = trainer.step + steps
            summary = trainer.fit()
            if not summary:
                return {}
            rate = (trainer.step - before[0]) / max(trainer.train_seconds - before[1], 1e-6)
    return summary


def validation_curve(run_dir: Path) -> list[dict]:
    """The run's validation records (metrics.jsonl): training seconds, step and every metric."""
    curve = []
    for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record.get("kind") == "val":
            curve.append({k: v for k, v in record.items() if k != "kind" and isinstance(v, (int, float))})
    return curve


def final_metrics(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def run_cell(spec: dict) -> dict:
    """Train and score one cell (see the module docstring); its figures."""
    from ngpkit.runs import start_session
    from ngpkit.tasks import get_method
    from ngpkit.tasks.config import from_dict

    method = get_method(spec["method"])
    config = from_dict(method.config_cls, spec["config"], f"cell {spec['name']}")
    run_dir = Path(spec["run_dir"])
    session = start_session(method, config, run_dir, preset=spec.get("preset"), ablations=spec.get("ablations"))
    count, size = parameters(session.task)
    if "ladder" in spec["schedule"]:
        try:
            summary = train_ladder(session.trainer, sorted(spec["schedule"]["ladder"]))
        finally:
            if session.lock is not None:
                session.lock.release()
    else:
        summary = session.fit()
    if not summary:
        raise KeyboardInterrupt
    result = {"steps": int(summary["step"]), "train_seconds": round(summary["train_seconds"], 3),
              "wall_seconds": round(summary["wall_seconds"], 3), "samples_per_s": summary.get("samples_per_s"),
              "final": final_metrics(summary), "curve": validation_curve(run_dir), "param_count": count,
              "param_bytes": size, "peak_rss_train_gb": peak_rss_gb()}
    if method.family == "radiance":
        result["train_views"] = len(session.scene.train_indices())
    evaluate = spec.get("evaluate") or {}
    if evaluate and method.family == "radiance":
        from ngpkit.report import evaluate_run

        scored = evaluate_run(run_dir, split=evaluate.get("split", "auto"), every=int(evaluate.get("every", 1)),
                              with_lpips=bool(evaluate.get("lpips", True)))
        result["eval"] = {"split": scored["split"], "label": scored["label"], "views": len(scored["views"]),
                          **{k: v for k, v in scored["mean"].items() if v is not None}}
    result["peak_rss_gb"] = peak_rss_gb()
    return result


def main() -> int:
    try:
        result = run_cell(json.loads(sys.stdin.read()))
    except NgpError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr, flush=True)
        return 130
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
