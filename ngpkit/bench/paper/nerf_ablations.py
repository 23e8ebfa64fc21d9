"""`ngp bench paper nerf-ablations`: the nine rows of NeRF's Table 2 (positional encoding, view
dependence and hierarchical sampling removed, fewer images, fewer and more frequencies) at a CPU
scale: one scene at a downscale, a preset, the same training time per row, each row scored on
held-out views by the evaluation protocol; Spearman's rho between our PSNR column and the
paper's, and the pairs of rows the two columns order differently."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from ngpkit.bench.paper.cells import Cell, make_cell, run_cells
from ngpkit.bench.paper.output import fmt, markdown_table, seconds_label, write_outputs
from ngpkit.bench.paper.stats import spearman, swapped_pairs
from ngpkit.bench.paper.values import nerf_rows, nerf_scene_rows, paper_values, source_line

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


def rank_agreement(rows: list[dict], column: str) -> dict:
    """Spearman's rho of our PSNR against the paper's `column` ("mean": Table 2, "scene": the
    scene's column of Table 6) and the pairs the two order differently; {} without that column."""
    ours = [r["ours"]["psnr"] for r in rows]
    theirs = [(r["paper"] if column == "mean" else r.get("paper_scene") or {}).get("psnr") for r in rows]
    if None in ours or None in theirs:
        return {}
    pairs = swapped_pairs([r["name"] for r in rows], theirs, ours)
    return {"rho": spearman(theirs, ours), "swapped_pairs": [{"paper_higher": a, "paper_lower": b} for a, b in pairs]}


def run_ablations(s: AblationSettings, out: Path) -> dict:
    """Run (or read back) every row, write OUT/nerf-ablations.{md,json,png}; the results."""
    cells = ablation_cells(s)
    summary = ablation_summary(s, cells, run_cells(cells, out, cell_summary))
    write_outputs(out, summary, ablation_markdown, lambda f: plot_ablations(f, summary["rows"], summary))
    for column in ("mean", "scene"):
        if summary[f"against_{column}"]:
            print(f"Spearman's rho, our PSNR against the paper's {column if column == 'mean' else summary['scene']} "
                  f"column: {fmt(summary[f'against_{column}']['rho'], 3)}", flush=True)
    return summary


def ablation_summary(s: AblationSettings, cells: list[Cell], results: list[dict]) -> dict:
    """The rows (the paper's, its scene's where it has one, ours) and the rank agreements."""
    scene_rows = {r["name"]: r for r in nerf_scene_rows(Path(s.scene).name)}
    rows = []
    for paper, cell, result in zip(nerf_rows(), cells, results):
        ev = result.get("eval", {})
        rows.append({"row": paper["row"], "name": paper["name"], "label": paper["label"], "paper": paper,
                     "paper_scene": scene_rows.get(paper["name"]),
                     "ours": {**row_settings(cell, result), "psnr": ev.get("psnr"), "ssim": ev.get("ssim"),
                              "lpips": ev.get("lpips"), "steps": result["steps"],
                              "train_seconds": result["train_seconds"], "views": ev.get("views"),
                              "split": ev.get("label")}})
    summary = {"claim": CLAIM, "settings": {**asdict(s), "scene": str(s.scene)}, "scene": Path(s.scene).name,
               "rows": rows, "against_mean": rank_agreement(rows, "mean"), "against_scene": rank_agreement(rows, "scene"),
               "source": f"{source_line('nerf_table2')}; per scene: {paper_values()['nerf_table6']['where']}"}
    return summary


def _samples(samples: list) -> str:
    return f"({samples[0]}, {samples[1] if samples[1] else '-'})"


def ablation_markdown(summary: dict) -> str:
    """The table of the rows, ours beside the paper's (its mean and, for one of its scenes, that
    scene's column), with rho and the swapped pairs."""
    s, rows, scene = summary["settings"], summary["rows"], summary["scene"]
    by_name = {r["name"]: r for r in rows}
    per_scene = all(r["paper_scene"] for r in rows)
    header = ["row", "setting", "input", "L", "(Nc, Nf)", "images", "steps"]
    for metric in ("PSNR", "SSIM", "LPIPS"):
        header += [f"{metric} paper"] + ([f"{metric} paper, {scene}"] if per_scene else []) + [f"{metric} ours"]
    body = []
    for r in rows:
        cells = [r["row"], r["label"], r["ours"]["input"], fmt(r["ours"]["L"]), _samples(r["ours"]["samples"]),
                 fmt(r["ours"]["images"]), f"{r['ours']['steps']:,}"]
        for metric, digits in (("psnr", 2), ("ssim", 3), ("lpips", 3)):
            cells += [fmt(r["paper"][metric], digits)] + ([fmt(r["paper_scene"][metric], digits)] if per_scene else []) \
                + [fmt(r["ours"][metric], digits)]
        body.append(cells)
    first = rows[0]["ours"]
    scale = (f"Ours: {scene} at downscale {s['downscale']}, preset {s['preset']}, "
             f"{seconds_label(60 * s['minutes'])} per row (wall clock of the whole run, --max-minutes), scored by the evaluation "
             f"protocol on {first['views']} views of the {first['split']} split (every {s['eval_every']}th); "
             "without hierarchical sampling a row takes the preset's network queries per ray as coarse samples. "
             "Paper: its 8 synthetic scenes at 800x800 (the mean, Table 2" + (f", and {scene}'s column of Table 6"
                                                                             if per_scene else "") +
             "), trained for 100-300 k steps on a GPU.")
    parts = ["# NeRF's Table 2 on a CPU", scale, markdown_table(header, body)]
    for column, what in (("mean", "the paper's mean"), ("scene", f"the paper's {scene} column")):
        agreement = summary[f"against_{column}"]
        if not agreement:
            continue
        swapped = agreement["swapped_pairs"]
        pairs = "; ".join(f"{by_name[p['paper_higher']]['label']} ({fmt(by_name[p['paper_higher']]['ours']['psnr'])} "
                          f"dB) below {by_name[p['paper_lower']]['label']} "
                          f"({fmt(by_name[p['paper_lower']]['ours']['psnr'])} dB)" for p in swapped) or "none"
        parts.append(f"Against {what}: Spearman's rho of the PSNR columns **{fmt(agreement['rho'], 3)}** "
                     f"({len(rows)} rows); the pairs we order the other way ({len(swapped)} of "
                     f"{len(rows) * (len(rows) - 1) // 2}): {pairs}.")
    parts += [f"Source of the paper's values: {summary['source']}.", ""]
    return "\n\n".join(parts)


def plot_ablations(figure, rows: list[dict], summary: dict) -> None:
    """Our PSNR against the paper's (its mean, and the scene's column where it has one), one
    labelled point per row."""
    columns = [("mean", "paper", "mean of 8 scenes")]
    if summary["against_scene"]:
        columns.append(("scene", "paper_scene", summary["scene"]))
    for i, (column, key, what) in enumerate(columns):
        ax = figure.add_subplot(1, len(columns), i + 1)
        xs = [r[key]["psnr"] for r in rows]
        ys = [r["ours"]["psnr"] for r in rows]
        ax.scatter(xs, ys)
        for r, x, y in zip(rows, xs, ys):
            if y is not None:
                ax.annotate(f"{r['row']}) {r['label']}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xlabel(f"paper: PSNR (dB, {what}, GPU)")
        ax.set_ylabel("ours: PSNR (dB, held-out views, CPU scale)")
        rho = summary[f"against_{column}"].get("rho")
        ax.set_title(f"NeRF Table 2 ablations: Spearman's rho = {fmt(rho, 3)}", fontsize=10)
        ax.grid(True, alpha=0.3)
