"""The papers' published values (`values.json` beside this module): NeRF's Table 2 (and its
per-scene Table 6), Instant-NGP's Table 2, its frequency baseline (Appendix D), Figure 4's cache cliff and Figure 6. Each block
carries its source (paper, table or figure, page), its metrics' units, what it was verified
against and what could not be verified; reading checks that they are there."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

from ngpkit.errors import NgpError

VALUES_FILE = Path(__file__).with_name("values.json")
BLOCKS = ("nerf_table2", "nerf_table6", "ngp_table2", "ngp_frequency_baseline", "ngp_figure4", "ngp_figure6")
SOURCE_FIELDS = ("paper", "where", "metrics", "verified", "unverified")


def check_values(values: Any, where: str = str(VALUES_FILE)) -> dict:
    """`values` if every block is there with its source fields and units; else an NgpError naming
    the file and the field."""
    if not isinstance(values, dict):
        raise NgpError(f"{where}: expected an object")
    for block in BLOCKS:
        entry = values.get(block)
        if not isinstance(entry, dict):
            raise NgpError(f"{where}: {block}: missing")
        for name in SOURCE_FIELDS:
            if name not in entry:
                raise NgpError(f"{where}: {block}.{name}: missing (every block names its source)")
        for metric, spec in entry["metrics"].items():
            if not isinstance(spec, dict) or not spec.get("unit"):
                raise NgpError(f"{where}: {block}.metrics.{metric}.unit: missing")
        if not isinstance(entry["unverified"], list):
            raise NgpError(f"{where}: {block}.unverified: expected a list")
    return values


@cache
def paper_values() -> dict:
    """The published values, read once and checked (`check_values`)."""
    try:
        values = json.loads(VALUES_FILE.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise NgpError(f"{VALUES_FILE}: cannot be read ({exc})") from None
    return check_values(values)


def nerf_rows() -> list[dict]:
    """NeRF's Table 2, rows 1 to 9 in the paper's order."""
    return paper_values()["nerf_table2"]["rows"]


def nerf_scene_rows(scene: str) -> list[dict]:
    """NeRF's Table 6 for one of its scenes: [{name, psnr, ssim, lpips}] in Table 2's row order;
    empty for another scene."""
    table = paper_values()["nerf_table6"]
    if scene not in table["scene_order"]:
        return []
    column = table["scene_order"].index(scene)
    return [{"name": r["name"], **{m: r[m][column] for m in ("psnr", "ssim", "lpips")}} for r in table["rows"]]


def ngp_scene_rows(scene: str) -> list[dict]:
    """Instant-NGP's Table 2 for one scene (or "avg"): [{method, label, seconds, psnr}], in the
    paper's order; empty where `scene` is not one of its columns."""
    table = paper_values()["ngp_table2"]
    order = table["scene_order"]
    if scene not in order:
        return []
    column = order.index(scene)
    return [{"method": r["method"], "label": r["label"], "seconds": r["seconds"], "psnr": r["psnr"][column]}
            for r in table["rows"]]


def paper_budgets() -> list[float]:
    """The training times (seconds) of Instant-NGP's Table 2 rows for the hash encoding."""
    return [r["seconds"] for r in paper_values()["ngp_table2"]["rows"] if r["method"] == "hash"]


def frequency_overrides() -> dict:
    """Config overrides of Instant-NGP for "Ours: Frequency" (Appendix D): the frequency encoding
    with the paper's position frequencies, a 7-layer density MLP and a 1-layer colour MLP of 256
    neurons, learning rate 1e-3. The view direction keeps its spherical harmonics (the paper
    encodes it with 4 frequencies; ngpkit's colour MLP has no such option)."""
    d = paper_values()["ngp_frequency_baseline"]
    return {"model.encoding": "frequency", "model.freq_bands": d["position_frequencies"],
            "model.hidden": d["neurons"], "model.density_layers": d["density_hidden_layers"],
            "model.color_layers": d["color_hidden_layers"], "optim.lr": d["learning_rate"]}


def figure4() -> dict:
    """Instant-NGP's Figure 4 block: the T range and where the speed drops on the paper's GPU."""
    return paper_values()["ngp_figure4"]


def figure6() -> dict:
    """Instant-NGP's Figure 6 block: the image, and per T the parameter count (and PSNR)."""
    return paper_values()["ngp_figure6"]


def source_line(block: str) -> str:
    """'paper, where' of a block, for the tables' captions."""
    entry = paper_values()[block]
    return f"{entry['paper']}; {entry['where']}"
