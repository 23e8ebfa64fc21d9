"""Frustum thumbnails for `ngp view`, which opens a run from RUN/scene.json without its images.

When the dataset is still there (its path in the run's config, or `--data`), its images are read
again at a coarse downscale (each decoded, shrunk and dropped in turn: a few MB in all) in a
background thread, and the training frustums get their thumbnails once it is done. A dataset that
is gone or no longer matches the run leaves the frustums without images and says so in one line.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from ngpkit.viewer.scene_objects import THUMBNAIL_SIDE

log = logging.getLogger("ngpkit.viewer")


def coarse_downscale(width: int, height: int) -> int:
    """The extra integer downscale that leaves a view at least twice THUMBNAIL_SIDE on its longer side."""
    return max(1, max(width, height) // (2 * THUMBNAIL_SIDE))


def dataset_train_images(run_dir: Path, data: Path | None, scene) -> list[np.ndarray] | None:
    """The training views' images of `scene` (a run's scene without images) read from the dataset at a
    coarse downscale, in the scene's training order; None (with a log line) when that is not possible."""
    from ngpkit.runs import read_run

    info = read_run(run_dir)
    config = info.config
    path = Path(data) if data is not None else Path(config.data.path)
    if (data is None and not config.data.path) or not path.exists():
        log.info("frustums without thumbnails: the dataset %s is not there", path)
        return None
    width, height = (int(v) for v in (scene.cameras.width.max(), scene.cameras.height.max()))
    section = dataclasses.replace(config.data, path=str(path), cache_dir="",
                                  downscale=config.data.downscale * coarse_downscale(width, height))
    try:
        loaded = info.method.load_data(dataclasses.replace(config, data=section))
    except Exception as exc:  # the thumbnails are a nicety: the viewer runs on without them
        log.info("frustums without thumbnails: cannot read %s (%s)", path, exc)
        return None
    ours, theirs = list(scene.train_indices()), list(loaded.train_indices())
    if [scene.names[i] for i in ours] != [loaded.names[i] for i in theirs]:
        log.info("frustums without thumbnails: %s no longer holds this run's training views", path)
        return None
    return [np.asarray(loaded.images[i]) for i in theirs]
