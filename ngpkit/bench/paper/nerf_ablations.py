"""`ngp bench paper nerf-ablations`: the nine rows of NeRF's Table 2 (positional encoding, view
dependence and hierarchical sampling removed, fewer images, fewer and more frequencies) at a CPU
scale: one scene at a downscale, a preset, the same training time per row, each row scored on
held-out views by the evaluation protocol; Spearman's rho between our PSNR column and the
paper's, and the pairs of rows the two columns order differently."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from ngpkit.bench.paper.cells import Cell, make_cell, run_cells
from ngpkit.bench.paper.output import fmt, markdown_table, write_outputs
from ngpkit.bench.paper.stats import spearman, swapped_pairs
from ngpkit.bench.paper.values import nerf_rows, source_line

CLAIM = "nerf-ablations"
# each row of the paper's table as ngpkit's ablations (ngpkit.tasks.nerf.ABLATIONS)
ROW_ABLATIONS = {"no-pe-vd-h": ["no-pe", "no-viewdirs", "no-hierarchical"], "no-pe": ["no-pe"],
                 "no-viewdirs": ["no-viewdirs"], "no-hierarchical": ["no-hierarchical"], "25-images": ["25-images"],
                 "50-images": ["50-images"], "L5": ["L5"], "L15": ["L15"], "complete": []}


@dataclass
class AblationSettings:
    """The CPU scale of the table: scene, image downscale, preset, minutes of training per row
    (wall clock of the whole run, as --max-minutes), the held-out views scored (every k-th of the
    protocol's split), validation views, LPIPS on or off."""

    scene: Path
    minutes: float = 2.5
    downscale: int = 8
    preset: str = "cpu-small"
    eval_every: int = 4
    val_views: int = 3
    lpips: bool = True


def ablation_cells(s: AblationSettings) -> list[Cell]:
    """One cell per row of the paper's table, in its order. Without hierarchical sampling a row
    takes as many coarse samples as the preset's network queries per ray (coarse + coarse + fine),
    as the paper's (256, -) row does for its (64, 128)."""
    from ngpkit.tasks import build_config, get_method

    base = build_config(get_method("nerf"), s.preset)
    queries = 2 * base.sampler.n_coarse + base.sampler.n_fine
    cells = []
    for row in nerf_rows():
        ablations = ROW_ABLATIONS[row["name"]]
        overrides = {"data.path": str(Path(s.scene).resolve()), "data.downscale": s.downscale, "loop.steps": 10**9,
                     "loop.max_minutes": s.minutes, "loop.val_every": 0, "loop.val_views": s.val_views}
        if "no-hierarchical" in ablations:
            overrides.update({"sampler.n_coarse": queries, "sampler.n_fine": 0})
        cells.append(make_cell(CLAIM, row["name"], f"{row['row']}) {row['label']}", "nerf", {"minutes": s.minutes},
                               overrides, {"split": "auto", "every": s.eval_every, "lpips": s.lpips}, s.preset,
                               ablations))
    return cells


def cell_summary(cell: Cell, result: dict) -> str:
    ev = result.get("eval", {})
    return f"{fmt(ev.get('psnr'))} dB on {ev.get('views')} {ev.get('label')} views, {result['steps']:,} steps"


def row_settings(cell: Cell, result: dict) -> dict:
    """What the row trained with: input, L, (Nc, Nf), training images."""
    model, sampler = cell.config["model"], cell.config["sampler"]
    return {"input": "xyz theta phi" if model["use_viewdirs"] else "xyz",
            "L": model["pos_freqs"] or None, "samples": [sampler["n_coarse"], sampler["n_fine"] or None],
            "images": result.get("train_views")}


def run_ablations(s: AblationSettings, out: Path) -> dict:
    """Run (or read back) every row, write OUT/nerf-ablations.{md,json,png}; the results."""
    cells = ablation_cells(s)
    results = run_cells(cells, out, cell_summary)
    rows = []
    for paper, cell, result in zip(nerf_rows(), cells, results):
        ev = result.get("eval", {})
        rows.append({"row": paper["row"], "name": paper["name"], "label": paper["label"], "paper": paper,
                     "ours": {**row_settings(cell, result), "psnr": ev.get("psnr"), "ssim": ev.get("ssim"),
                              "lpips": ev.get("lpips"), "steps": result["steps"],
                              "train_seconds": result["train_seconds"], "views": ev.get("views"),
                              "split": ev.get("label")}})
    names = [r["name"] for r in rows]
    ours = [r["ours"]["psnr"] for r in rows]
    theirs = [r["paper"]["psnr"] for r in rows]
    rho = spearman(theirs, ours) if None not in ours else None
    swapped = [{"paper_higher": a, "paper_lower": b} for a, b in swapped_pairs(names, theirs, ours)] \
        if None not in ours else []
    summary = {"claim": CLAIM, "settings": {**asdict(s), "scene": str(s.scene)}, "rows": rows, "spearman_rho": rho,
               "swapped_pairs": swapped, "source": source_line("nerf_table2")}
    write_outputs(out, summary, ablation_markdown, lambda f: plot_ablations(f, rows, rho))
    print(f"Spearman's rho, our PSNR against the paper's: {fmt(rho, 3)}", flush=True)
    return summary


def _samples(samples: list) -> str:
    return f"({samples[0]}, {samples[1] if samples[1] else '-'})"


def ablation_markdown(summary: dict) -> str:
    """The table of the rows, ours beside the paper's, with rho and the swapped pairs."""
    s, rows = summary["settings"], summary["rows"]
    by_name = {r["name"]: r for r in rows}
    table = markdown_table(
        ["row", "setting", "input", "L", "(Nc, Nf)", "images", "steps", "PSNR paper", "PSNR ours", "SSIM paper",
         "SSIM ours", "LPIPS paper", "LPIPS ours"],
        [[r["row"], r["label"], r["ours"]["input"], fmt(r["ours"]["L"]), _samples(r["ours"]["samples"]),
          fmt(r["ours"]["images"]), f"{r['ours']['steps']:,}", fmt(r["paper"]["psnr"]), fmt(r["ours"]["psnr"]),
          fmt(r["paper"]["ssim"], 3), fmt(r["ours"]["ssim"], 3), fmt(r["paper"]["lpips"], 3),
          fmt(r["ours"]["lpips"], 3)] for r in rows])
    first = rows[0]["ours"]
    scale = (f"Ours: {Path(s['scene']).name} at downscale {s['downscale']}, preset {s['preset']}, "
             f"{s['minutes']:g} minutes per row (wall clock of the whole run, --max-minutes), scored by the evaluation "
             f"protocol on {first['views']} views of the {first['split']} split (every {s['eval_every']}th); "
             "without hierarchical sampling a row takes the preset's network queries per ray as coarse samples. "
             "Paper: the mean of its 8 synthetic scenes at 800x800, trained to convergence on a GPU.")
    swapped = summary["swapped_pairs"]
    pairs = "; ".join(f"{by_name[p['paper_higher']]['label']} ({fmt(by_name[p['paper_higher']]['ours']['psnr'])} dB) "
                      f"below {by_name[p['paper_lower']]['label']} ({fmt(by_name[p['paper_lower']]['ours']['psnr'])} dB)"
                      for p in swapped) or "none"
    return "\n\n".join([
        "# NeRF's Table 2 on a CPU", scale, table,
        f"Spearman's rho between our PSNR column and the paper's: **{fmt(summary['spearman_rho'], 3)}** "
        f"({len(rows)} rows).",
        f"Pairs of rows we order differently from the paper ({len(swapped)} of {len(rows) * (len(rows) - 1) // 2}): "
        f"{pairs}.",
        f"Source of the paper's values: {summary['source']}.", ""])


def plot_ablations(figure, rows: list[dict], rho: float | None) -> None:
    """Our PSNR against the paper's, one labelled point per row, and the diagonal's offset."""
    ax = figure.add_subplot(1, 1, 1)
    xs = [r["paper"]["psnr"] for r in rows]
    ys = [r["ours"]["psnr"] for r in rows]
    ax.scatter(xs, ys)
    for r, x, y in zip(rows, xs, ys):
        if y is not None:
            ax.annotate(f"{r['row']}) {r['label']}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlabel("paper: PSNR (dB, mean of 8 scenes, GPU)")
    ax.set_ylabel("ours: PSNR (dB, held-out views, CPU scale)")
    ax.set_title(f"NeRF Table 2 ablations: Spearman's rho = {fmt(rho, 3)}")
    ax.grid(True, alpha=0.3)
