"""What a paper claim writes into OUT: its markdown (tables and notes), its results as JSON and
its plot, each to a temporary file renamed into place (`ngpkit.runio.atomic_output`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ngpkit.runio import atomic_output, atomic_write_text, write_json


def fmt(value: Any, digits: int = 2, unit: str = "") -> str:
    """A table cell: a number to `digits` decimals (and its unit), an em dash for None."""
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def seconds_label(seconds: float) -> str:
    """1 s, 15 s, 1 min, 2.5 min, 1 h."""
    if seconds < 60:
        return f"{seconds:.3g} s"
    if seconds < 3600:
        return f"{seconds / 60:.3g} min"
    return f"{seconds / 3600:.3g} h"


def megabytes(n: int | None) -> str:
    """Bytes as MB (KB below 0.1 MB)."""
    if n is None:
        return "—"
    return f"{n / 2**10:.0f} KB" if n < 2**20 / 10 else f"{n / 2**20:.1f} MB"


def count_label(n: int | None) -> str:
    """117 k, 2.7 M."""
    if n is None:
        return "—"
    if n >= 10**6:
        return f"{n / 1e6:.1f} M"
    if n >= 10**3:
        return f"{n / 1e3:.0f} k"
    return str(n)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table (cells already formatted)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_outputs(out: Path, summary: dict, markdown: Callable[[dict], str], plot: Callable[[Any], None]) -> dict:
    """OUT/CLAIM.md (`markdown(summary)`), OUT/CLAIM.json (`summary`, with the paths written under
    "outputs") and OUT/CLAIM.png (`plot(figure)` draws on a matplotlib figure); `summary`."""
    out, claim = Path(out), summary["claim"]
    paths = {"markdown": out / f"{claim}.md", "json": out / f"{claim}.json", "plot": out / f"{claim}.png"}
    summary["outputs"] = {k: str(v) for k, v in paths.items()}
    atomic_write_text(paths["markdown"], markdown(summary))
    write_json(paths["json"], summary)
    write_plot(paths["plot"], plot)
    return summary


def write_plot(path: Path, plot: Callable[[Any], None]) -> None:
    """Draw with `plot(figure)` on a matplotlib figure (Agg, no display) and save it as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = plt.figure(figsize=(10, 6), dpi=100)
    try:
        plot(figure)
        figure.tight_layout()
        with atomic_output(Path(path), suffix=".png") as tmp:
            figure.savefig(tmp, format="png")
    finally:
        plt.close(figure)
