"""Validation during training: PSNR on a few held-out views, the first one saved beside its
ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngpkit.data.scene import Scene
from ngpkit.evaluation.views import held_out, pick_views
from ngpkit.imsave import save_png
from ngpkit.metrics import psnr


class ViewValidator:
    """Scores `count` views of the scene's held-out split (announced once when there is none)."""

    def __init__(self, task, scene: Scene, count: int = 3, announce: bool = True):
        self.task, self.scene = task, scene
        self.views = pick_views(held_out(scene), count)
        if announce and not self.views.honest:
            print(f"note: {scene.root} has no val or test split; validation scores {len(self.views.indices)} "
                  "training views (labelled 'training views')", flush=True)

    def __call__(self, step: int, out_dir: Path | None) -> dict:
        values = []
        for k, index in enumerate(self.views.indices):
            out = self.task.render_view(self.scene, index)
            gt = self.scene.image_float(index)
            values.append(psnr(out["rgb"], gt))
            if out_dir is not None and k == 0:
                save_png(Path(out_dir) / f"{Path(self.scene.names[index]).name}.png", np.concatenate([out["rgb"], gt], 1))
        return {"psnr": float(np.mean(values)), "split": self.views.label, "views": len(values)}
