"""`ngp bench paper ngp-time-table`: Instant-NGP's Table 2 row of a Blender scene. Two runs per
scene, the hash encoding and "Ours: Frequency" (the same renderer and sampler with the frequency
encoding and the larger MLPs of the paper's Appendix D), each validated on the same held-out
views at the paper's training times (times a CPU factor, `minutes`) and at the doubling times
between, within one run; the speed-up of hash over frequency at equal PSNR is the frequency run's
training time over the time the hash run's curve first reaches the frequency run's final PSNR."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from ngpkit.bench.paper.cells import Cell, make_cell, run_cells
from ngpkit.bench.paper.output import fmt, markdown_table, seconds_label, write_outputs
from ngpkit.bench.paper.stats import time_to_reach, value_at
from ngpkit.bench.paper.values import frequency_overrides, ngp_scene_rows, paper_budgets, paper_values, source_line

CLAIM = "ngp-time-table"
METHODS = ("hash", "frequency")


@dataclass
class TimeTableSettings:
    """The scenes, the training times standing for the paper's five (minutes; default the paper's
    own), the image downscale, the validation views of the curve and the protocol's view step."""

    scenes: list[Path]
    minutes: list[float] = field(default_factory=lambda: [s / 60.0 for s in paper_budgets()])
    downscale: int = 4
    val_views: int = 5
    eval_every: int = 4


def curve_rungs(budgets: list[float]) -> list[float]:
    """The training seconds a run is validated at: the budgets and the doubling times from the
    first to the last (none within 10 % of a budget), to the millisecond."""
    rungs, last = sorted(budgets), max(budgets)
    t = rungs[0] * 2
    while t < last:
        if all(abs(t - b) > 0.1 * b for b in budgets):
            rungs.append(t)
        t *= 2
    return sorted({round(r, 3) for r in rungs})


def time_cells(s: TimeTableSettings) -> list[Cell]:
    """Per scene, the hash run and the frequency run, both validated at `curve_rungs`."""
    rungs = curve_rungs([60.0 * m for m in s.minutes])
    cells = []
    for scene in s.scenes:
        base = {"data.path": str(Path(scene).resolve()), "data.downscale": s.downscale, "loop.steps": 1,
                "loop.max_minutes": None, "loop.val_every": 0, "loop.val_minutes": None,
                "loop.val_views": s.val_views}
        for method in METHODS:
            overrides = {**base, **(frequency_overrides() if method == "frequency" else {})}
            label = f"{Path(scene).name}: {'Hash' if method == 'hash' else 'Frequency'}"
            cells.append(make_cell(CLAIM, f"{Path(scene).name}-{method}", label, "ngp", {"ladder": rungs}, overrides,
                                   {"split": "auto", "every": s.eval_every, "lpips": True}))
    return cells


def cell_summary(cell: Cell, result: dict) -> str:
    last = result["curve"][-1] if result["curve"] else {}
    return (f"{fmt(last.get('psnr'))} dB after {seconds_label(round(result['train_seconds'], 1))} of training, "
            f"{result['steps']:,} steps")


def psnr_curve(result: dict) -> list[tuple[float, float]]:
    """(training seconds, validation PSNR) of a run."""
    return [(p["train_seconds"], p["psnr"]) for p in result["curve"] if p.get("psnr") is not None]


def speedup(hash_curve: list[tuple[float, float]], freq_curve: list[tuple[float, float]]) -> dict:
    """The frequency run's final PSNR, when the hash curve first reaches it, and the ratio of the
    two training times ("by": reached by the hash curve's first point, so a lower bound; "never":
    not reached)."""
    if not freq_curve or not hash_curve:
        return {"target_psnr": None, "frequency_seconds": None, "hash_seconds": None, "how": "never", "speedup": None}
    freq_seconds, target = freq_curve[-1]
    hash_seconds, how = time_to_reach(hash_curve, target)
    return {"target_psnr": target, "frequency_seconds": freq_seconds, "hash_seconds": hash_seconds, "how": how,
            "speedup": freq_seconds / hash_seconds if hash_seconds else None}


def paper_speedup(scene: str) -> dict | None:
    """The same measure on the paper's own rows of `scene`: its Frequency (5 min) PSNR on its hash
    points (1 s to 5 min)."""
    rows = ngp_scene_rows(scene)
    if not rows:
        return None
    hashes = [(r["seconds"], r["psnr"]) for r in rows if r["method"] == "hash"]
    freqs = [(r["seconds"], r["psnr"]) for r in rows if r["method"] == "frequency"]
    return speedup(hashes, sorted(freqs))


def scene_summary(scene: Path, budgets: list[float], hash_result: dict, freq_result: dict) -> dict:
    """The scene's rows (paper and ours at each budget), the speed-ups and the runs' figures."""
    name = Path(scene).name
    paper = ngp_scene_rows(name)
    curves = {"hash": psnr_curve(hash_result), "frequency": psnr_curve(freq_result)}
    rows = []
    for paper_seconds, ours_seconds in zip(paper_budgets(), budgets):
        row = {"paper_seconds": paper_seconds, "seconds": ours_seconds}
        for method in METHODS:
            published = [r["psnr"] for r in paper if r["method"] == method and r["seconds"] == paper_seconds]
            row[f"paper_{method}"] = published[0] if published else None
            row[method] = value_at(curves[method], ours_seconds)
        rows.append(row)
    runs = {}
    for method, result in (("hash", hash_result), ("frequency", freq_result)):
        runs[method] = {"steps": result["steps"], "train_seconds": result["train_seconds"],
                        "ms_per_step": 1000.0 * result["train_seconds"] / max(result["steps"], 1),
                        "samples_per_s": result["samples_per_s"], "param_count": result["param_count"],
                        "eval": result.get("eval", {}), "curve": curves[method]}
    return {"scene": name, "rows": rows, "runs": runs, "speedup": speedup(curves["hash"], curves["frequency"]),
            "paper_speedup": paper_speedup(name)}


def run_time_table(s: TimeTableSettings, out: Path) -> dict:
    """Run (or read back) both runs of every scene; write OUT/ngp-time-table.{md,json,png}."""
    cells = time_cells(s)
    results = run_cells(cells, out, cell_summary)
    budgets = [60.0 * m for m in s.minutes]
    scenes = [scene_summary(scene, budgets, results[2 * i], results[2 * i + 1]) for i, scene in enumerate(s.scenes)]
    summary = {"claim": CLAIM, "settings": {**asdict(s), "scenes": [str(p) for p in s.scenes]}, "scenes": scenes,
               "paper_claim": paper_values()["ngp_table2"]["speedup_claim"],
               "paper_step_ms": paper_values()["ngp_table2"]["step_ms"], "source": source_line("ngp_table2")}
    write_outputs(out, summary, time_markdown, lambda f: plot_time(f, scenes))
    for sc in scenes:
        print(f"{sc['scene']}: hash over frequency at equal PSNR: {speedup_text(sc['speedup'])}", flush=True)
    return summary


def speedup_text(sp: dict | None) -> str:
    if not sp or sp["target_psnr"] is None:
        return "—"
    if sp["how"] == "never":
        return (f"the hash run never reached the frequency run's {sp['target_psnr']:.2f} dB "
                f"(after {seconds_label(round(sp['frequency_seconds'], 1))})")
    bound = "at least " if sp["how"] == "by" else ""
    return (f"{bound}{sp['speedup']:.1f}x: {sp['target_psnr']:.2f} dB after "
            f"{seconds_label(round(sp['frequency_seconds'], 1))} with frequency, {sp['how']} "
            f"{seconds_label(round(sp['hash_seconds'], 1))} with hash")


def time_markdown(summary: dict) -> str:
    s = summary["settings"]
    factors = [60 * m / p for m, p in zip(s["minutes"], paper_budgets())]
    times = (f"the paper's training times x {factors[0]:.3g}" if max(factors) <= 1.01 * min(factors) else
             f"training times {', '.join(seconds_label(round(60 * m, 2)) for m in s['minutes'])} for the paper's")
    parts = ["# Instant-NGP's Table 2 on a CPU: hash against frequency encoding",
             f"Ours: downscale {s['downscale']}, {times} (training time, the steps alone); PSNR of the validation during one run on {s['val_views']} held-out views at the run's "
             "resolution (read between validations in log time); Ours: Frequency has the paper's Appendix D network "
             "(frequency encoding, 16 position frequencies, density MLP 7 x 256, colour MLP 1 x 256, lr 1e-3) with "
             "the view direction in spherical harmonics. Paper: 800x800 test views, one RTX 3090."]
    for sc in summary["scenes"]:
        table = markdown_table(
            ["paper's time", "our time", "Hash, paper", "Hash, ours", "Frequency, paper", "Frequency, ours"],
            [[seconds_label(r["paper_seconds"]), seconds_label(round(r["seconds"], 2)), fmt(r["paper_hash"]),
              fmt(r["hash"]), fmt(r["paper_frequency"]), fmt(r["frequency"])] for r in sc["rows"]])
        runs = sc["runs"]
        figures = "; ".join(
            f"{m}: {runs[m]['steps']:,} steps in {seconds_label(round(runs[m]['train_seconds'], 1))} "
            f"({runs[m]['ms_per_step']:.0f} ms a step; paper {summary['paper_step_ms'][m]} ms), "
            f"{runs[m]['param_count']:,} parameters, protocol on {runs[m]['eval'].get('views')} "
            f"{runs[m]['eval'].get('label')} views: {fmt(runs[m]['eval'].get('psnr'))} dB / "
            f"{fmt(runs[m]['eval'].get('ssim'), 3)} / {fmt(runs[m]['eval'].get('lpips'), 3)}" for m in METHODS)
        claim = summary["paper_claim"]
        parts += [f"## {sc['scene']}", table,
                  f"Speed-up of hash over frequency at equal PSNR: **{speedup_text(sc['speedup'])}**; the paper's own "
                  f"rows of this scene, read the same way: {speedup_text(sc['paper_speedup'])} (the paper claims "
                  f"{claim['low']}-{claim['high']}x).",
                  f"Runs (PSNR / SSIM / LPIPS by the evaluation protocol at the end): {figures}."]
    parts += [f"Source of the paper's values: {summary['source']}.", ""]
    return "\n\n".join(parts)


def plot_time(figure, scenes: list[dict]) -> None:
    """PSNR against training time (log), ours as lines, the paper's points as markers."""
    for i, sc in enumerate(scenes):
        ax = figure.add_subplot(1, len(scenes), i + 1)
        for method, colour in (("hash", "tab:blue"), ("frequency", "tab:orange")):
            curve = sc["runs"][method]["curve"]
            ax.plot([t for t, _ in curve], [p for _, p in curve], "-o", color=colour, ms=3, label=f"ours: {method}")
            paper = [(r["paper_seconds"], r[f"paper_{method}"]) for r in sc["rows"] if r[f"paper_{method}"]]
            if paper:
                ax.plot([t for t, _ in paper], [p for _, p in paper], "--s", color=colour, alpha=0.5,
                        label=f"paper: {method} (GPU)")
        sp = sc["speedup"]
        if sp["target_psnr"] is not None:
            ax.axhline(sp["target_psnr"], color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("training time (s)")
        ax.set_ylabel("PSNR (dB)")
        ratio = "—" if sp["speedup"] is None else f"{'>= ' if sp['how'] == 'by' else ''}{sp['speedup']:.1f}x"
        ax.set_title(f"{sc['scene']}: hash over frequency at equal PSNR {ratio} (dotted: frequency's final PSNR)",
                     fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
