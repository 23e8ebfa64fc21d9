"""Choosing views of a scene: fewer training views (the NeRF paper's 25 / 50 image ablations)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ngpkit.data.scene import Scene


def limit_train_views(scene: Scene, count: int | None) -> Scene:
    """Keep `count` evenly spaced training views (None or 0: all)."""
    if not count:
        return scene
    train = scene.train_indices()
    keep = train[np.linspace(0, len(train) - 1, min(count, len(train))).round().astype(np.int64)]
    splits = dict(scene.splits)
    splits["train"] = np.unique(keep)
    return dataclasses.replace(scene, splits=splits)
