"""Creating and reopening run directories for radiance-field methods.

A run holds config.json (method, data, resolved model and loop configs), normalization.json
(the dataset-to-method frame), checkpoint.pt, metrics and renders. `open_run` rebuilds the task
from those files, optionally on another copy of the scene (`data`), reusing the stored frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ngpkit.data.normalize import apply_normalization
from ngpkit.data.scene import Normalization, Scene
from ngpkit.errors import RunError
from ngpkit.runio import load_checkpoint, read_json, write_json
from ngpkit.tasks import Method, get_method
from ngpkit.train import TrainConfig


@dataclass
class RunInfo:
    method: Method
    model_config: Any
    train_config: TrainConfig
    data: Path
    downscale: int
    normalization: Normalization


def load_dataset(data: Path, downscale: int = 1, strict: bool = False) -> Scene:
    from ngpkit.data import load_scene

    return load_scene(Path(data), downscale=downscale, strict=strict)


def from_fields(cls: type, values: dict) -> Any:
    """Dataclass from a JSON dict; unknown keys are an error (a run from another version)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise RunError(f"config has unknown {cls.__name__} fields: {', '.join(sorted(unknown))}")
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in values:
            v = values[f.name]
            out[f.name] = tuple(v) if isinstance(v, list) and "tuple" in str(f.type) else v
    return cls(**out)


def write_run_config(run_dir: Path, info: RunInfo) -> None:
    write_json(run_dir / "config.json", {
        "method": info.method.name,
        "data": str(info.data),
        "downscale": info.downscale,
        "model": info.model_config,
        "train": info.train_config,
    })
    write_json(run_dir / "normalization.json", info.normalization.to_dict())


def read_run_config(run_dir: Path) -> RunInfo:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run directory")
    cfg = read_json(run_dir / "config.json")
    try:
        method = get_method(cfg["method"])
        model = from_fields(method.config_cls, cfg["model"])
        train = from_fields(TrainConfig, cfg["train"])
        norm = Normalization.from_dict(read_json(run_dir / "normalization.json"))
        return RunInfo(method, model, train, Path(cfg["data"]), int(cfg.get("downscale", 1)), norm)
    except KeyError as exc:
        raise RunError(f"{run_dir / 'config.json'}: missing key {exc}") from exc


def open_run(run_dir: Path, data: Path | None = None, device: str = "cpu", downscale: int | None = None):
    """(info, task, scene) with the trained weights loaded; `scene` is in the method's frame."""
    info = read_run_config(run_dir)
    state = load_checkpoint(run_dir)
    scene = load_dataset(data or info.data, downscale if downscale is not None else info.downscale)
    scene = apply_normalization(scene, info.normalization)
    task = info.method.build(scene, info.model_config, torch.device(device))
    task.load_state_dict(state["task"])
    return info, task, scene
