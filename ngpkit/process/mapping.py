"""Mapping: pycolmap's global (GLOMAP-style: rotation averaging, global positioning, bundle
adjustment) or incremental mapper over the verified matches of the database, with a progress bar
that counts the images of the model being built (never past the number of images) and, for the
incremental mapper, a time limit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

MAPPERS = ("auto", "incremental", "global")
MIN_MODEL_SIZE = 3
MAX_MODELS = 5  # incremental: models tried on the images left out of the first ones


@dataclass
class Mapped:
    """The models one mapper built, largest first, and what it took."""

    mapper: str
    models: list  # pycolmap.Reconstruction, largest first
    seconds: float
    stopped_at_limit: bool = False


def _bar(total: int, desc: str, progress: bool):
    """A bar in a terminal, plain lines in a log (`ngpkit.progress.bar`)."""
    from ngpkit.progress import bar

    return bar(total=total, desc=desc, unit="img", enabled=progress)


def _largest_first(manager) -> list:
    models = [manager.get(i) for i in range(manager.size())]
    return sorted((m for m in models if m.num_reg_images() >= MIN_MODEL_SIZE), key=lambda m: m.num_reg_images(), reverse=True)


def map_incremental(pycolmap, db: Path, image_dir: Path, count: int, opt, progress: bool) -> Mapped:
    """COLMAP's incremental mapper, stopped after opt.mapper_seconds; the bar shows the images of
    the model being built."""
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = MIN_MODEL_SIZE
    options.max_num_models = MAX_MODELS
    options.num_threads = opt.threads
    options.random_seed = int(opt.seed)
    options.extract_colors = True
    options.image_path = image_dir
    options.max_runtime_seconds = int(opt.mapper_seconds)
    manager = pycolmap.ReconstructionManager()
    start = time.perf_counter()
    with pycolmap.Database.open(db) as database, _bar(count, "mapping (incremental)", progress) as bar:
        pipeline = pycolmap.IncrementalPipeline(options, database, manager)

        def show() -> None:
            if manager.size():
                bar.n = min(count, manager.get(manager.size() - 1).num_reg_images())
                bar.set_postfix_str(f"model {manager.size()}", refresh=False)
                bar.refresh()

        for kind in ("INITIAL_IMAGE_PAIR_REG_CALLBACK", "NEXT_IMAGE_REG_CALLBACK"):
            pipeline.add_callback(getattr(pycolmap.IncrementalPipelineCallback, kind), show)
        pipeline.run()
        stopped = bool(pipeline.check_reached_max_runtime())
    return Mapped("incremental", _largest_first(manager), time.perf_counter() - start, stopped)


def map_global(pycolmap, db: Path, image_dir: Path, count: int, opt, progress: bool) -> Mapped:
    """pycolmap's global mapper (GLOMAP): it has no per-image steps, so the bar moves once, to
    the images of the model it built."""
    options = pycolmap.GlobalPipelineOptions()
    options.min_model_size = MIN_MODEL_SIZE
    options.num_threads = opt.threads
    options.random_seed = int(opt.seed)
    options.image_path = image_dir
    manager = pycolmap.ReconstructionManager()
    start = time.perf_counter()
    with pycolmap.Database.open(db) as database, _bar(count, "mapping (global)", progress) as bar:
        pycolmap.GlobalPipeline(options, database, manager).run()
        models = _largest_first(manager)
        for model in models:
            model.extract_colors_for_all_images(str(image_dir))
        bar.n = min(count, models[0].num_reg_images()) if models else 0
        bar.refresh()
    return Mapped("global", models, time.perf_counter() - start)


def run_mapper(pycolmap, name: str, db: Path, image_dir: Path, count: int, opt, progress: bool) -> Mapped:
    """One mapper by name ("global" or "incremental")."""
    mapper = {"global": map_global, "incremental": map_incremental}[name]
    return mapper(pycolmap, db, image_dir, count, opt, progress)
