"""Validation during training: PSNR on a few held-out views, the first one saved beside its
ground truth.

Under a time budget (the run's `ngpkit.clock.TimeBudget`, `--max-minutes`) validation renders a
downscaled copy of large views so that one round costs at most VAL_BUDGET_FRACTION of the budget: before the first round one view
is rendered at a coarse probe resolution and timed, the factor (a power of two) is chosen from
that cost per pixel, and it doubles whenever a measured round still exceeds its share. The
ground truth is area-averaged by the same factor; the factor is logged ("validating at 1/4
resolution") and recorded with each round. Every duration is read from the budget's run clock
(`RunClock.now`), the run's one clock. `ngp eval` always scores at full resolution.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ngpkit.clock import TimeBudget
from ngpkit.data.scene import Scene
from ngpkit.evaluation.masks import masked_psnr, view_mask
from ngpkit.evaluation.views import held_out, pick_views
from ngpkit.imsave import save_png

VAL_BUDGET_FRACTION = 0.05  # one validation round costs at most this share of a --max-minutes budget
PROBE_PIXELS = 4096  # the timing probe renders one view downscaled to about this many pixels
MAX_FACTOR = 64


def area_downscale(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor boxes of an (H, W, ...) array (the edge rows and columns that do
    not fill a box are dropped, as `Cameras.scaled` rounds the size down)."""
    if factor == 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    box = image[: h * factor, : w * factor].reshape(h, factor, w, factor, *image.shape[2:])
    return box.mean(axis=(1, 3)).astype(image.dtype)


class ViewValidator:
    """Scores `count` views of the scene's held-out split (announced once when there is none);
    under the run's time `budget` (one with a limit), at the resolution that fits its share."""

    def __init__(self, task, scene: Scene, count: int = 3, announce: bool = True, budget: TimeBudget | None = None):
        self.task, self.scene = task, scene
        self.views = pick_views(held_out(scene), count)
        self.budget = budget if budget is not None and budget.limit else None
        self.budget_seconds = None if self.budget is None else self.budget.limit
        self.factor: int | None = 1 if self.budget_seconds is None else None  # None: not chosen yet
        if announce and not self.views.honest:
            print(f"note: {scene.root} has no val or test split; validation scores {len(self.views.indices)} "
                  "training views (labelled 'training views')", flush=True)

    @property
    def allowed_seconds(self) -> float | None:
        return None if self.budget_seconds is None else VAL_BUDGET_FRACTION * self.budget_seconds

    def _pixels(self, index: int) -> int:
        return int(self.scene.cameras.width[index]) * int(self.scene.cameras.height[index])

    def _render(self, index: int, factor: int) -> dict[str, np.ndarray]:
        if factor == 1:
            return self.task.render_view(self.scene, index)
        cams = self.scene.cameras[[index]].scaled(1.0 / factor)
        # whole boxes only, as area_downscale keeps them (scaled() rounds 31.5 up)
        cams = dataclasses.replace(cams, width=self.scene.cameras.width[[index]] // factor,
                                   height=self.scene.cameras.height[[index]] // factor)
        return self.task.render_camera(cams, 0, float(self.scene.near[index]), float(self.scene.far[index]))

    def choose_factor(self) -> int:
        """Time one view at a coarse probe resolution and return the smallest power-of-two
        downscale at which a round of every view fits VAL_BUDGET_FRACTION of the budget."""
        first = self.views.indices[0]
        probe = 1
        while self._pixels(first) // (probe * probe) > PROBE_PIXELS and probe < MAX_FACTOR:
            probe *= 2
        clock = self.budget.clock
        start = clock.now()
        self._render(first, probe)
        per_pixel = (clock.now() - start) / max(self._pixels(first) // (probe * probe), 1)
        full = per_pixel * sum(self._pixels(i) for i in self.views.indices)
        factor = 1
        while full / (factor * factor) > self.allowed_seconds and factor < MAX_FACTOR:
            factor *= 2
        return factor

    def _announce(self) -> None:
        if self.factor > 1:
            print(f"validating at 1/{self.factor} resolution (one round within {VAL_BUDGET_FRACTION:.0%} of the "
                  f"{self.budget_seconds / 60.0:g}-minute budget; `ngp eval` scores at full resolution)", flush=True)

    def __call__(self, step: int, out_dir: Path | None) -> dict:
        if self.factor is None:
            self.factor = self.choose_factor()
            self._announce()
        factor = self.factor
        start = None if self.budget is None else self.budget.clock.now()
        values = []
        for k, index in enumerate(self.views.indices):
            out = self._render(index, factor)
            gt = area_downscale(self.scene.image_float(index), factor)
            mask = view_mask(self.scene, index)
            keep = None if mask is None else (area_downscale(mask, factor) > 0.999).astype(np.float32)
            values.append(masked_psnr(out["rgb"], gt, keep))
            if out_dir is not None and k == 0:
                save_png(Path(out_dir) / f"{Path(self.scene.names[index]).name}.png", np.concatenate([out["rgb"], gt], 1))
        if start is not None and self.budget.clock.now() - start > self.allowed_seconds and factor < MAX_FACTOR:
            self.factor = factor * 2  # the next round renders a quarter of the pixels
            self._announce()
        return {"psnr": float(np.mean(values)), "split": self.views.label, "views": len(values),
                "downscale": factor}
