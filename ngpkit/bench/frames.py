"""Frame times of a trained radiance run by render-time setting (`ngp bench frames`).

Every variant (a set of `sampler.render.*` values) is opened once; then the chosen views are
rendered in rounds, each round rendering every variant in turn (in reversed order every other
round), all in one process, so that the variants' ratios hold on a machine whose speed drifts.
Each variant's PSNR against the views' images comes from its first round.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ngpkit.errors import NgpError
from ngpkit.metrics import mse_to_psnr
from ngpkit.runs import open_run, reopen_with_render_settings

TRAINED = "trained"


@dataclass(frozen=True)
class FrameVariant:
    """One render-time setting to time: a label and the `sampler.render.*` values it sets."""

    label: str
    settings: dict[str, Any] = field(default_factory=dict)


def parse_samples(text: str) -> FrameVariant:
    """'trained' (the trained counts) or 'P1,...,Pn/K': each proposal network's samples per ray and
    the field's, as `sampler.render.samples` and `sampler.render.field_samples` (a proposal run's)."""
    text = text.strip()
    if text == TRAINED:
        return FrameVariant(TRAINED)
    proposals, slash, field_samples = text.partition("/")
    try:
        counts = [int(v) for v in proposals.split(",")]
        k = int(field_samples)
    except ValueError:
        counts, k = [], 0
    if not slash or not counts or min(counts + [k]) < 1:
        raise NgpError(f"--samples expects '{TRAINED}' or proposal counts and the field's, e.g. 32,16/16; got '{text}'")
    return FrameVariant(text, {"sampler.render.samples": counts, "sampler.render.field_samples": k})


def bench_frames(run_dir: Path, data: Path | None, variants: Sequence[FrameVariant], split: str,
                 positions: list[int] | None, repeats: int, common: dict[str, Any],
                 select: Callable[[Sequence[int], str, list[int] | None], list[int]],
                 report: Callable[[str], None] = print) -> dict:
    """Median and fastest seconds per frame and mean PSNR of each variant over the views of `split`
    at `positions` (`select` turns the split's indices and the positions into scene indices),
    rendered `repeats` times each; `common` settings apply to every variant."""
    if repeats < 1:
        raise NgpError(f"--repeats must be at least 1, got {repeats}")
    if not variants:
        raise NgpError("give at least one --samples variant")
    base = open_run(run_dir, data, images=True, render_settings=common or None)
    if base.info.method.family != "radiance":
        raise NgpError(f"{run_dir}: `ngp bench frames` times radiance fields; this is a {base.info.method.name} run")
    opened = [_variant(base, common, v) for v in variants]
    scene = base.scene
    indices = select(scene.split_indices(split), split, positions)
    truth = {i: scene.image_float(i) for i in indices}
    seconds: list[list[float]] = [[] for _ in variants]
    psnr: list[list[float]] = [[] for _ in variants]
    for round_index in range(repeats):
        order = list(range(len(variants)))
        if round_index % 2:
            order.reverse()
        for v in order:
            for i in indices:
                start = time.perf_counter()
                out = opened[v].task.render_view(opened[v].scene, i)
                seconds[v].append(time.perf_counter() - start)
                if round_index == 0:
                    psnr[v].append(mse_to_psnr(float(np.mean((out["rgb"] - truth[i]) ** 2))))
        report(f"round {round_index + 1}/{repeats}: " + ", ".join(
            f"{variants[v].label} {statistics.median(seconds[v][-len(indices):]):.2f} s" for v in range(len(variants))))
    width, height = (int(d) for d in truth[indices[0]].shape[1::-1])
    first_median = statistics.median(seconds[0])
    rows = [{"label": variant.label, "settings": {**common, **variant.settings},
             "seconds_median": statistics.median(s), "seconds_min": min(s), "seconds": s,
             "ratio": statistics.median(s) / first_median, "psnr_mean": float(np.mean(p)), "psnr": p}
            for variant, s, p in zip(variants, seconds, psnr)]
    return {"run": str(run_dir), "split": split, "views": indices, "width": width, "height": height,
            "repeats": repeats, "variants": rows}


def _variant(base, common: dict[str, Any], variant: FrameVariant):
    """The run with the variant's settings, on the data `base` loaded; errors name the variant."""
    if not variant.settings:
        return base
    try:
        return reopen_with_render_settings(base, {**common, **variant.settings})
    except NgpError as error:
        raise NgpError(f"--samples {variant.label}: {error}") from None


def format_frames(result: dict) -> str:
    """The result as a table: one line per variant."""
    lines = [f"{len(result['views'])} view(s) of the {result['split']} split, {result['width']}x{result['height']}, "
             f"{result['repeats']} round(s), interleaved in one process:",
             f"{'variant':>16}  {'median s':>9}  {'fastest s':>9}  {'ratio':>6}  {'PSNR dB':>8}"]
    for row in result["variants"]:
        lines.append(f"{row['label']:>16}  {row['seconds_median']:9.2f}  {row['seconds_min']:9.2f}  "
                     f"{row['ratio']:6.2f}  {row['psnr_mean']:8.3f}")
    return "\n".join(lines)
