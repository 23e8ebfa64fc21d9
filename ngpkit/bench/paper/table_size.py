"""`ngp bench paper ngp-table-size`: Instant-NGP's Figure 4 on this CPU. For the image, SDF and
NeRF tasks, one run per hash-table size T = 2^k (`log2_T`): quality against training time (PSNR
of the image, IoU of the SDF, held-out PSNR of the NeRF), training throughput, trainable
parameters and their bytes, and the run's peak RSS; the table says up to which T quality rises
and where the throughput falls as a level's table outgrows this CPU's caches."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from ngpkit.bench.paper.cells import Cell, make_cell, run_cells
from ngpkit.bench.paper.output import fmt, markdown_table, megabytes, seconds_label, write_outputs
from ngpkit.bench.paper.stats import rising_prefix
from ngpkit.bench.paper.values import figure4, source_line

CLAIM = "ngp-table-size"
CURVE_POINTS = 6  # validations per run (every minutes / CURVE_POINTS of training, and at the end)
ENTRY_BYTES = 4  # ngpkit's tables hold float32 entries
# task -> (method, the metric plotted, its name, its unit)
TASKS = {"image": ("image", "psnr", "PSNR", "dB"), "sdf": ("sdf", "iou", "IoU", ""), "nerf": ("ngp", "psnr", "PSNR", "dB")}


@dataclass
class TableSizeSettings:
    """The data of each task (None: the task is left out), the sizes (log2 T), the training time
    per run, and for the NeRF its downscale, validation views and the protocol's view step."""

    image: Path | None = None
    mesh: Path | None = None
    scene: Path | None = None
    log2_T: list[int] = field(default_factory=lambda: [14, 16, 18, 20, 22])
    minutes: float = 1.0
    downscale: int = 4
    val_views: int = 3
    eval_every: int = 10

    def tasks(self) -> list[tuple[str, Path]]:
        given = (("image", self.image), ("sdf", self.mesh), ("nerf", self.scene))
        return [(task, Path(path)) for task, path in given if path is not None]


def size_cells(s: TableSizeSettings) -> list[Cell]:
    """One cell per task and T, in that order."""
    cells = []
    for task, path in s.tasks():
        method = TASKS[task][0]
        for k in s.log2_T:
            overrides = {"data.path": str(path.resolve()), "model.log2_T": k, "loop.steps": 10**9,
                         "loop.max_minutes": s.minutes, "loop.val_every": 0, "loop.val_minutes": s.minutes / CURVE_POINTS}
            evaluate = {}
            if task == "sdf":
                overrides["eval.mesh_resolution"] = 0  # the IoU is the figure; no marching cubes at the end
            if task == "nerf":
                overrides.update({"data.downscale": s.downscale, "loop.val_views": s.val_views})
                evaluate = {"split": "auto", "every": s.eval_every, "lpips": False}
            cells.append(make_cell(CLAIM, f"{task}-T{k}", f"{task} {path.name}, T=2^{k}", method,
                                   {"minutes": s.minutes}, overrides, evaluate))
    return cells


def task_of(cell: Cell) -> str:
    return cell.name.split("-T")[0]


def cell_metric(task: str, result: dict) -> float | None:
    """The figure of a run: the protocol's PSNR for the NeRF, the final validation's otherwise."""
    if task == "nerf":
        return result.get("eval", {}).get("psnr", result["final"].get("psnr"))
    return result["final"].get(TASKS[task][1])


def cell_summary(cell: Cell, result: dict) -> str:
    task = task_of(cell)
    _, _, name, unit = TASKS[task]
    return (f"{name} {fmt(cell_metric(task, result), 4 if task == 'sdf' else 2)}{(' ' + unit) if unit else ''}, "
            f"{result['steps']:,} steps, {megabytes(result['param_bytes'])} of parameters, "
            f"peak RSS {result['peak_rss_gb']:.2f} GB")


def cpu_caches() -> dict[str, int]:
    """This CPU's data caches by level ("L1", "L2", "L3": bytes of one instance), from sysfs;
    empty where it cannot be read."""
    caches: dict[str, int] = {}
    for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            kind = (index / "type").read_text().strip()
            level = (index / "level").read_text().strip()
            size = (index / "size").read_text().strip()
        except OSError:
            continue
        if kind in ("Data", "Unified") and size.endswith("K"):
            caches[f"L{level}"] = int(size[:-1]) * 1024
    return caches


def level_bytes(log2_T: int, features: int = 2) -> int:
    """Bytes of one hashed level's table (2^T entries of `features` float32)."""
    return 2**log2_T * features * ENTRY_BYTES


def fits(nbytes: int, caches: dict[str, int]) -> str:
    """The smallest cache a level's table fits in ("L2"), or "RAM"."""
    for name in ("L1", "L2", "L3"):
        if name in caches and nbytes <= caches[name]:
            return name
    return "RAM"


def task_summary(task: str, path: Path, ks: list[int], results: list[dict], caches: dict[str, int]) -> dict:
    """The task's rows (one per T), up to which T its figure rises, and its throughput per T
    against the smallest T's."""
    rows = []
    for k, r in zip(ks, results):
        rows.append({"log2_T": k, "metric": cell_metric(task, r), "steps": r["steps"], "samples_per_s": r["samples_per_s"],
                     "param_count": r["param_count"], "param_bytes": r["param_bytes"],
                     "peak_rss_gb": r["peak_rss_gb"], "level_bytes": level_bytes(k),
                     "fits": fits(level_bytes(k), caches), "train_seconds": r["train_seconds"],
                     "curve": [(p["train_seconds"], p.get(TASKS[task][1])) for p in r["curve"]]})
    first = rows[0]["samples_per_s"] or 1.0
    for row in rows:
        row["throughput_vs_first"] = (row["samples_per_s"] or 0.0) / first
    rising = rising_prefix([row["metric"] for row in rows])
    return {"task": task, "data": str(path), "rows": rows, "rises_up_to_log2_T": ks[rising - 1] if rising else None}


def run_table_size(s: TableSizeSettings, out: Path) -> dict:
    """Run (or read back) every task at every T; write OUT/ngp-table-size.{md,json,png}."""
    cells = size_cells(s)
    results = run_cells(cells, out, cell_summary)
    caches = cpu_caches()
    tasks, n = [], len(s.log2_T)
    for i, (task, path) in enumerate(s.tasks()):
        tasks.append(task_summary(task, path, s.log2_T, results[i * n:(i + 1) * n], caches))
    summary = {"claim": CLAIM, "settings": {**asdict(s), **{k: str(v) for k, v in
                                                             (("image", s.image), ("mesh", s.mesh), ("scene", s.scene))
                                                             if v is not None}},
               "caches": caches, "tasks": tasks, "paper": figure4(), "source": source_line("ngp_figure4")}
    write_outputs(out, summary, size_markdown, lambda f: plot_sizes(f, tasks))
    for t in tasks:
        print(f"{t['task']}: {TASKS[t['task']][2]} rises with T up to T=2^{t['rises_up_to_log2_T']}", flush=True)
    return summary


def size_markdown(summary: dict) -> str:
    s, caches, paper = summary["settings"], summary["caches"], summary["paper"]
    cache_text = ", ".join(f"{k} {v / 2**20:g} MiB" for k, v in caches.items()) or "unknown"
    parts = ["# Instant-NGP's Figure 4 on a CPU: quality, speed and memory against the hash-table size",
             f"Ours: {seconds_label(60 * s['minutes'])} per run (wall clock, --max-minutes), validated every "
             f"{seconds_label(60 * s['minutes'] / CURVE_POINTS)} of training; the NeRF at downscale {s['downscale']}, scored "
             f"at the end by the evaluation protocol (every {s['eval_every']}th held-out view), the SDF by the IoU of "
             f"its inside on fixed uniform points. This CPU's caches (one instance each): {cache_text}; a hashed "
             f"level's table is 2^T x 2 features x {ENTRY_BYTES} bytes.",
             f"Paper (GPU): curves for T = 2^{paper['log2_T_range'][0]} to 2^{paper['log2_T_range'][1]}; the "
             f"encoding's speed stays about constant up to T = 2^{paper['constant_speed_max_log2_T']} and drops "
             f"beyond, where one level outgrows the {paper['gpu']}'s {paper['l2_cache_bytes'] / 2**20:g} MB L2 cache "
             f"({paper['bytes_per_entry']}-byte entries)."]
    for t in summary["tasks"]:
        _, _, name, unit = TASKS[t["task"]]
        digits = 4 if t["task"] == "sdf" else 2
        table = markdown_table(
            ["T", f"{name}{' (' + unit + ')' if unit else ''}", "steps", "M samples/s", "vs smallest T",
             "parameters", "parameter bytes", "a level's table", "fits in", "peak RSS"],
            [[f"2^{r['log2_T']}", fmt(r["metric"], digits), f"{r['steps']:,}",
              fmt((r["samples_per_s"] or 0) / 1e6, 3), f"{r['throughput_vs_first']:.2f}", f"{r['param_count']:,}",
              megabytes(r["param_bytes"]), megabytes(r["level_bytes"]), r["fits"], f"{r['peak_rss_gb']:.2f} GB"]
             for r in t["rows"]])
        parts += [f"## {t['task']}: {Path(t['data']).name}", table,
                  f"{name} rises with T up to T = 2^{t['rises_up_to_log2_T']}."]
    parts += [f"Source of the paper's figure: {summary['source']}.", ""]
    return "\n\n".join(parts)


def plot_sizes(figure, tasks: list[dict]) -> None:
    """One panel per task: its figure against training time, one line per T (legend: the
    parameter bytes and the peak RSS)."""
    for i, t in enumerate(tasks):
        ax = figure.add_subplot(1, len(tasks), i + 1)
        for r in t["rows"]:
            points = [(x, y) for x, y in r["curve"] if y is not None]
            ax.plot([x for x, _ in points], [y for _, y in points], "-o", ms=3,
                    label=f"2^{r['log2_T']}: {megabytes(r['param_bytes'])}, RSS {r['peak_rss_gb']:.1f} GB")
        _, _, name, unit = TASKS[t["task"]]
        ax.set_xlabel("training time (s)")
        ax.set_ylabel(f"{name}{' (' + unit + ')' if unit else ''}")
        ax.set_title(f"{t['task']}: {Path(t['data']).name}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
