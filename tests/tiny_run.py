"""A tiny trained NeRF run for the render / video / report / viewer tests (a second or two on a CPU)."""

from __future__ import annotations

from pathlib import Path

import torch

from ngpkit.data import load_scene
from ngpkit.data.normalize import apply_normalization
from ngpkit.data.synthetic import generate
from ngpkit.run import RunInfo, write_run_config
from ngpkit.tasks import get_method
from ngpkit.train import TrainConfig, Trainer

TINY_NERF = dict(depth=2, width=32, skip_layer=0, n_coarse=8, n_fine=8, rays=64, val_views=2)


def make_tiny_run(root: Path, steps: int = 30, res: int = 24, views: int = 8) -> Path:
    """Synthesise a scene under `root`, train a tiny NeRF on it for `steps` steps; returns the run dir
    (config.json, normalization.json, checkpoint.pt, metrics.json(l), val/ renders)."""
    data = generate(Path(root) / "scene", res=res, views=views)
    method = get_method("nerf")
    scene = load_scene(data)
    norm = method.normalize(scene)
    config = method.config_cls(**TINY_NERF)
    train = TrainConfig(**{**method.train_defaults, "steps": steps, "val_every": steps // 2},
                        lr=5e-3, progress=False, tensorboard=False, checkpoint_every=0)
    run_dir = Path(root) / "run"
    write_run_config(run_dir, RunInfo(method, config, train, data.resolve(), 1, norm))
    task = method.build(apply_normalization(scene, norm), config, torch.device("cpu"))
    Trainer(task, train, run_dir).fit()
    return run_dir
