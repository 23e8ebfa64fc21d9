"""Honest splits: the held-out views of a scene, and a loud label when there are none.

Validation and `ngp eval` never fall back to training views silently: a scene without a "val" or
"test" split is scored on training views only when allowed, with the figure labelled
"training views" wherever it is reported (metrics.json, report.md, `ngp runs`).
"""

from __future__ import annotations

from dataclasses import dataclass

from ngpkit.data.scene import Scene
from ngpkit.errors import NgpError

HELD_OUT_SPLITS = ("val", "test")  # preference order for validation during training
TRAINING_VIEWS = "training views"


@dataclass(frozen=True)
class HeldOut:
    split: str  # the split the views come from
    indices: list[int]  # scene view indices

    @property
    def honest(self) -> bool:
        return self.split != "train"

    @property
    def label(self) -> str:
        """How a figure on these views is labelled: the split name, or "training views"."""
        return self.split if self.honest else TRAINING_VIEWS


def views_named(label: str) -> str:
    """A figure's label as a noun phrase: "test" -> "test views"; "training views" stays."""
    return label if label.endswith(" views") else f"{label} views"


def held_out(scene: Scene, split: str = "auto", preference: tuple[str, ...] = HELD_OUT_SPLITS,
             strict: bool = False) -> HeldOut:
    """The views of `split` ("auto": the first non-empty split of `preference`). With "auto" and
    no held-out split, the training views, unless `strict`, where that is an error."""
    if split != "auto":
        return HeldOut(split, [int(i) for i in scene.split_indices(split)])
    for name in preference:
        if name in scene.splits and len(scene.splits[name]):
            return HeldOut(name, [int(i) for i in scene.splits[name]])
    if strict:
        raise NgpError(f"{scene.root}: no held-out split ({' or '.join(preference)}); refusing to score training views "
                       "(--strict)")
    return HeldOut("train", [int(i) for i in scene.train_indices()])


def pick_views(views: HeldOut, count: int) -> HeldOut:
    """`count` views spread evenly over `views` (the first, then every len/count-th)."""
    step = max(1, len(views.indices) // max(count, 1))
    return HeldOut(views.split, views.indices[::step][:count])
