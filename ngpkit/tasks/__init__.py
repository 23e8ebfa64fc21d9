"""Tasks compose field + sampler + renderer and define loss and metrics.

`METHODS` is the registry of radiance-field methods the CLI trains (`--method`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from ngpkit.cameras import Normalization
from ngpkit.data.scene import Scene


@dataclass
class Method:
    name: str
    config_cls: type
    presets: dict[str, dict]
    normalize: Callable[[Scene], Normalization]  # dataset frame -> the method's frame
    build: Callable[..., Any]  # build(scene, config, device) -> Task
    train_defaults: dict  # TrainConfig fields this method sets (lr, betas, eps, steps)


def _nerf() -> Method:
    from ngpkit.data.normalize import forward_facing_normalization
    from ngpkit.tasks.nerf import PRESETS, NerfConfig, NerfTask

    def normalize(scene: Scene) -> Normalization:
        return forward_facing_normalization(scene) if scene.forward_facing else Normalization()

    return Method("nerf", NerfConfig, PRESETS, normalize, NerfTask,
                  {"betas": (0.9, 0.999), "eps": 1e-7, "steps": 200000, "val_every": 2500})


def _ngp() -> Method:
    from ngpkit.data.normalize import unit_cube_normalization
    from ngpkit.tasks.ngp import PRESETS, NgpConfig, NgpTask

    return Method("ngp", NgpConfig, PRESETS, unit_cube_normalization, NgpTask,
                  {"betas": (0.9, 0.99), "eps": 1e-15, "lr": 1e-2, "steps": 30000, "val_every": 1000})


_FACTORIES = {"nerf": _nerf, "ngp": _ngp}
METHOD_NAMES = tuple(_FACTORIES)


def get_method(name: str) -> Method:
    from ngpkit.errors import NgpError

    if name not in _FACTORIES:
        raise NgpError(f"unknown method '{name}' (choose from {', '.join(METHOD_NAMES)})")
    return _FACTORIES[name]()
