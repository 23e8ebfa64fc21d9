"""`ngp bench paper gigapixel`: Instant-NGP's Figure 6 on this CPU. The generated gigapixel image
of `ngpkit.bench.gigapixel` (or a user's image) fitted once per hash-table size of the figure
(T = 2^12, 2^17, 2^22), streamed from its tiled cache, with the finest resolution at half the
image width as in the paper; PSNR over fixed random crops against training time, trainable
parameters per T beside the paper's, and each run's peak RSS."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from ngpkit.bench.paper.cells import Cell, make_cell, run_cells
from ngpkit.bench.paper.output import count_label, fmt, markdown_table, megabytes, seconds_label, write_outputs
from ngpkit.bench.paper.values import figure6, source_line

CLAIM = "gigapixel"
CURVE_POINTS = 4  # validations per run (every minutes / CURVE_POINTS of training, and at the end)
TILE = 256
CROP = 256  # the image task's eval.val_crop_size


@dataclass
class GigapixelSettings:
    """The image (None: the generated one, `size` pixels a side, kept in `work` with its tile
    cache), minutes per run, crops scored, and the sizes (log2 T)."""

    work: Path
    image: Path | None = None
    size: int = 32768
    minutes: float = 5.0
    crops: int = 64
    log2_T: list[int] = field(default_factory=lambda: [r["log2_T"] for r in figure6()["rows"]])


def prepare_image(s: GigapixelSettings) -> tuple[Path, int, int]:
    """(the image, its width, its height), generating it first when none is given, and its tile
    cache built once here, so that no run's time budget pays for it."""
    from ngpkit.data.tiled_image import open_tiled, source_size
    from ngpkit.progress import phase

    if s.image is None:
        from ngpkit.bench.gigapixel import generate_image

        with phase(f"generating the {s.size}x{s.size} image", delay=0):
            image = generate_image(Path(s.work) / f"texture_{s.size}.tif", s.size)
    else:
        image = Path(s.image)
    image = image.resolve()
    width, height = source_size(image)
    with phase(f"building the tile cache of {image.name}"):
        open_tiled(image, TILE, Path(s.work) / "cache")
    return image, width, height


def gigapixel_cells(s: GigapixelSettings, image: Path, width: int) -> list[Cell]:
    cells = []
    for k in s.log2_T:
        overrides = {"data.path": str(Path(image).resolve()), "data.stream": "always", "data.tile": TILE,
                     "data.cache_dir": str(Path(s.work).resolve() / "cache"), "model.log2_T": k,
                     "model.n_max": max(16, width // 2), "loop.steps": 10**9, "loop.max_minutes": s.minutes,
                     "loop.val_every": 0, "loop.val_minutes": s.minutes / CURVE_POINTS, "eval.val_crops": s.crops}
        cells.append(make_cell(CLAIM, f"T{k}", f"{image.name}, T=2^{k}", "image", {"minutes": s.minutes}, overrides))
    return cells


def cell_summary(cell: Cell, result: dict) -> str:
    return (f"{fmt(result['final'].get('psnr'))} dB over the crops, {result['steps']:,} steps, "
            f"{count_label(result['param_count'])} parameters, peak RSS {result['peak_rss_gb']:.2f} GB")


def run_gigapixel(s: GigapixelSettings, out: Path) -> dict:
    """Run (or read back) one fit per T; write OUT/gigapixel.{md,json,png}."""
    image, width, height = prepare_image(s)
    cells = gigapixel_cells(s, image, width)
    results = run_cells(cells, out, cell_summary)
    paper = {r["log2_T"]: r for r in figure6()["rows"]}
    rows = [{"log2_T": k, "paper_params": paper.get(k, {}).get("params"), "paper_psnr": paper.get(k, {}).get("psnr"),
             "params": r["param_count"], "param_bytes": r["param_bytes"], "psnr": r["final"].get("psnr"),
             "steps": r["steps"], "samples_per_s": r["samples_per_s"], "peak_rss_gb": r["peak_rss_gb"],
             "train_seconds": r["train_seconds"], "curve": [(p["train_seconds"], p.get("psnr")) for p in r["curve"]]}
            for k, r in zip(s.log2_T, results)]
    summary = {"claim": CLAIM, "settings": {**asdict(s), "work": str(s.work), "image": str(image)},
               "image": {"path": str(image), "width": width, "height": height}, "rows": rows,
               "paper": figure6(), "source": source_line("ngp_figure6")}
    return write_outputs(out, summary, gigapixel_markdown, lambda f: plot_gigapixel(f, rows))


def gigapixel_markdown(summary: dict) -> str:
    s, img, paper = summary["settings"], summary["image"], summary["paper"]
    pixels = img["width"] * img["height"]
    crop = min(CROP, img["width"], img["height"])  # the image task's crops shrink to fit a small image
    table = markdown_table(
        ["T", "parameters, paper", "parameters, ours", "parameter bytes", "PSNR paper (dB)", "PSNR ours (dB)",
         "steps", "M samples/s", "peak RSS"],
        [[f"2^{r['log2_T']}", count_label(r["paper_params"]), count_label(r["params"]), megabytes(r["param_bytes"]),
          fmt(r["paper_psnr"], 1), fmt(r["psnr"]), f"{r['steps']:,}", fmt((r["samples_per_s"] or 0) / 1e6, 3),
          f"{r['peak_rss_gb']:.2f} GB"] for r in summary["rows"]])
    return "\n\n".join([
        "# Instant-NGP's Figure 6 on a CPU: one image, three hash-table sizes",
        f"Ours: {Path(img['path']).name}, {img['width']}x{img['height']} ({count_label(pixels)} pixels), streamed "
        f"from its tiled cache; finest resolution {max(16, img['width'] // 2)} (half the width, as the paper); "
        f"{seconds_label(60 * s['minutes'])} per run (wall clock, --max-minutes); PSNR over {s['crops']} fixed random "
        f"{crop}x{crop} crops. Paper: {paper['image']['width']:,}x{paper['image']['height']:,} pixels on a GPU.",
        table, f"Source of the paper's values: {summary['source']} (unverified: {'; '.join(paper['unverified'])}).",
        ""])


def plot_gigapixel(figure, rows: list[dict]) -> None:
    ax = figure.add_subplot(1, 1, 1)
    for r in rows:
        points = [(x, y) for x, y in r["curve"] if y is not None]
        ax.plot([x for x, _ in points], [y for _, y in points], "-o", ms=3,
                label=f"2^{r['log2_T']}: {count_label(r['params'])} params ({megabytes(r['param_bytes'])}), "
                      f"RSS {r['peak_rss_gb']:.1f} GB")
    ax.set_xlabel("training time (s)")
    ax.set_ylabel("PSNR over the crops (dB)")
    ax.set_title("Figure 6 on a CPU: PSNR against training time per hash-table size")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
