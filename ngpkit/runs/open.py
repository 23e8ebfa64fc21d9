"""Reopening a run: its config, its task with the trained weights, and its data."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ngpkit.errors import RunError
from ngpkit.progress import phase
from ngpkit.runio import CHECKPOINT, load_checkpoint
from ngpkit.runs.layout import CONFIG, RunInfo, read_run
from ngpkit.runs.scene_file import read_scene
from ngpkit.tasks import Method
from ngpkit.tasks.config import apply_overrides, field_paths, resolve_key


@dataclass
class OpenRun:
    info: RunInfo
    task: Any
    scene: Any  # radiance: the task's Scene, in the method's frame; image / SDF: None
    render_settings: dict[str, Any] = dataclasses.field(default_factory=dict)  # set on it, by dotted path
    config: Any = None  # the config the task was built with
    # the method's data (docs/design.md, "Glossary") before its normalisation, what the task was
    # built on: a radiance run's Scene as read (or RUN/scene.json's), an image, a mesh; None when
    # not loaded
    data: Any = None


RENDER_SETTINGS = "sampler.render."  # the section of the config fields that only rendering reads


def open_run(run_dir: Path, data: Path | None = None, device: str = "cpu", with_data: bool | None = None,
             downscale: int | None = None, images: bool = True,
             render_settings: dict[str, Any] | None = None) -> OpenRun:
    """The run's task with its trained weights. Radiance runs load their scene (from `data`, another
    copy of the same dataset, or the path in the config) and reuse the stored normalisation; with
    `images=False` and no `data`, from RUN/scene.json instead (cameras, splits and semantics, no
    pixels: enough to render, export and view, even after the dataset moved). Image and SDF runs
    load their data only when `with_data` (e.g. to score against the mesh). `render_settings`:
    {key: value} of the config fields that only rendering reads (`sampler.render.*`, e.g. fewer
    samples per ray for a fast preview), set on the reopened run; any other key is an error."""
    info = read_run(run_dir)
    state = load_checkpoint(run_dir)
    config = info.config
    resolved = {}
    if render_settings:
        config, resolved = apply_render_settings(config, render_settings)
    if data is not None or downscale is not None:
        section = dataclasses.replace(config.data, path=str(data) if data is not None else config.data.path)
        if downscale is not None:
            section = dataclasses.replace(section, downscale=downscale)
        config = dataclasses.replace(config, data=section)
    radiance = info.method.family == "radiance"
    loaded = None
    if radiance and not images and data is None and downscale is None:
        loaded = read_scene(run_dir)
    if loaded is None and (radiance if with_data is None else with_data):
        loaded = _load_data(info, config, Path(run_dir), data is None)
    if not isinstance(state.get("task"), dict):
        raise checkpoint_mismatch(run_dir, info.method.name, KeyError("task"))
    return _built(info, config, loaded, torch.device(device), state["task"], resolved, Path(run_dir))


def reopen_with_render_settings(opened: OpenRun, render_settings: dict[str, Any]) -> OpenRun:
    """The same run with other render-time settings (as `open_run`'s): a new task with the same
    weights, built on the data already loaded (the images are not read or held twice)."""
    config, resolved = apply_render_settings(opened.config, render_settings)
    device = getattr(opened.task, "device", torch.device("cpu"))
    return _built(opened.info, config, opened.data, device, opened.task.state_dict(), resolved)


def _built(info: RunInfo, config: Any, loaded: Any, device: torch.device, task_state: dict,
           resolved: dict[str, Any], run_dir: Path | None = None) -> OpenRun:
    """The run's task built from `config` on `loaded` with the weights `task_state` (read from
    `run_dir`'s checkpoint, named when they do not fit)."""
    task = info.method.build(config, loaded, info.data_record, device)
    try:
        task.load_state_dict(task_state)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:  # another method's or size's weights
        raise checkpoint_mismatch(run_dir, info.method.name, exc) from None
    return OpenRun(info, task, task.scene if info.method.family == "radiance" else None, resolved, config, loaded)


def checkpoint_mismatch(run_dir: Path | None, method: str, exc: Exception) -> RunError:
    """The one-line error for weights that do not fit the task the run's config.json builds (a
    checkpoint copied from a run of another method or model size): the first difference torch
    names (its message lists them one a line under a heading)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()] or [repr(exc)]
    where = f"{Path(run_dir) / CHECKPOINT}: " if run_dir is not None else ""
    return RunError(f"{where}does not match the {method} model its {CONFIG} describes (a checkpoint of another "
                    f"run, method or model size?): {type(exc).__name__}: {lines[min(1, len(lines) - 1)][:200]}")


def apply_render_settings(config: Any, settings: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """(`config` with render-time fields (`sampler.render.*`) set, type-checked; the settings by their
    dotted paths); other keys are errors (they shaped the trained model, so changing them would not
    be what was trained)."""
    allowed = sorted(p for p in field_paths(config) if p.startswith(RENDER_SETTINGS))
    resolved = {}
    for key, value in settings.items():
        path = resolve_key(config, key)
        if not path.startswith(RENDER_SETTINGS):
            raise RunError(f"--set {key}: not a render-time setting; a trained run takes "
                           f"{', '.join(allowed) if allowed else 'none'}")
        resolved[path] = value
    return apply_overrides(config, settings), resolved


def _load_data(info: RunInfo, config: Any, run_dir: Path, stored_path: bool) -> Any:
    """The method's data from the config's path; a run whose dataset moved says how to point at it."""
    path = Path(config.data.path)
    if stored_path and config.data.path and not path.exists():
        raise RunError(f"{run_dir}: its data {path} is not there any more (moved?); pass --data NEW_PATH")
    return load_method_data(info.method, config)


def load_method_data(method: Method, config: Any) -> Any:
    """`method.load_data(config)`, saying what it loads (a large capture takes a while)."""
    what = {"radiance": "the scene's images", "image": "the image", "sdf": "the mesh"}[method.family]
    with phase(f"loading {what} from {config.data.path}"):
        return method.load_data(config)
