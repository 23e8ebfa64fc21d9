"""A tiny trained NeRF run for the render / video / report / viewer tests (a second or two on a CPU)."""

from __future__ import annotations

from pathlib import Path

from ngpkit.data.synthetic import generate
from ngpkit.runs import start_session
from ngpkit.tasks import build_config, get_method

TINY_NERF = {"model.layers": 2, "model.width": 32, "model.skip_layer": 0, "sampler.n_coarse": 8, "sampler.n_fine": 8,
             "sampler.rays": 64, "loop.val_views": 2}


def make_tiny_run(root: Path, steps: int = 30, res: int = 24, views: int = 8) -> Path:
    """Synthesise a scene under `root`, train a tiny NeRF on it for `steps` steps; returns the run dir
    (config.json, frame.json, checkpoint.pt, metrics.json(l), val/ renders)."""
    data = generate(Path(root) / "scene", res=res, views=views)
    method = get_method("nerf")
    config = build_config(method, overrides={
        **TINY_NERF, "data.path": str(data.resolve()), "optim.lr": 5e-3, "loop.steps": steps,
        "loop.val_every": steps // 2, "loop.progress": False, "loop.tensorboard": False, "loop.checkpoint_every": 0})
    session = start_session(method, config, Path(root) / "run")
    session.fit()
    return session.run_dir


def build_task(method_name: str, data: Path, comm=None, **overrides):
    """(task, config) of a method on `data` with config overrides (dotted or unique bare names),
    built as a new run would be (initial weights from seed 0); `comm`: its data-parallel workers."""
    import torch

    method = get_method(method_name)
    config = build_config(method, overrides={"data.path": str(data), **overrides})
    loaded = method.load_data(config)
    torch.manual_seed(0)
    return method.build(config, loaded, method.data_record(config, loaded), torch.device("cpu"), comm), config


def validator(task, count: int | None = None):
    """The held-out-view validator a radiance run trains with."""
    from ngpkit.evaluation import ViewValidator

    return ViewValidator(task, task.scene, count or task.config.loop.val_views, announce=False)


def trainer(task, run_dir: Path, steps: int, comm=None, **loop):
    """A Trainer for `task` (its own optim settings) running `steps` quiet steps (on the workers of
    `comm`, default one process)."""
    import dataclasses

    from ngpkit.train import Trainer

    settings = {"steps": steps, "val_every": 0, "progress": False, "tensorboard": False, "checkpoint_every": 0,
                **loop}
    config = task.config
    check = validator(task) if hasattr(task, "scene") else None
    return Trainer(task, dataclasses.replace(config.loop, **settings), config.optim, Path(run_dir), check, comm=comm)


def count_geometry(field) -> list[int]:
    """Wrap `field.geometry` so that each call records how many points it evaluates; returns the
    list the counts go to, call after call."""
    seen: list[int] = []
    geometry = field.geometry

    def counting(points, precomputed=None):
        seen.append(points.shape[0])
        return geometry(points, precomputed)

    field.geometry = counting
    return seen
