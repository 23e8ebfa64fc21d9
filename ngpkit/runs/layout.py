"""The files of a run directory and their reading and writing."""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import ngpkit
from ngpkit.errors import NgpError, RunError
from ngpkit.runio import read_json, write_json
from ngpkit.tasks import Method, get_method
from ngpkit.tasks.config import from_dict, to_dict

CONFIG = "config.json"
FRAME = "frame.json"
FORMAT_VERSION = 2  # the layout of config.json


@dataclass
class RunInfo:
    method: Method
    config: Any  # the method's config tree
    data_record: dict  # what the method keeps about its data, RUN/frame.json (Method.data_record)
    preset: str | None = None
    ablations: list[str] = field(default_factory=list)


def environment(details: dict | None = None) -> dict:
    """Versions and threads that produced a run (kept beside its config), with `details` (the
    resolved backend and precision, the image resolution, dates: see runs.pipeline.run_details)."""
    return {"ngpkit": ngpkit.__version__, "torch": torch.__version__, "python": platform.python_version(),
            "threads": torch.get_num_threads(), "machine": platform.machine(), **(details or {})}


def write_run(run_dir: Path, info: RunInfo, details: dict | None = None) -> None:
    run_dir = Path(run_dir)
    write_json(run_dir / CONFIG, {"format": FORMAT_VERSION, "method": info.method.name, "preset": info.preset,
                                  "ablations": list(info.ablations), "config": to_dict(info.config),
                                  "environment": environment(details)})
    write_json(run_dir / FRAME, info.data_record)


def read_environment(run_dir: Path) -> dict:
    """The environment a run recorded in config.json ({} when there is none)."""
    try:
        env = read_json(Path(run_dir) / CONFIG).get("environment", {})
    except (NgpError, AttributeError):
        return {}
    return env if isinstance(env, dict) else {}


def is_run(path: Path) -> bool:
    """Whether `path` holds a run's config.json and frame.json."""
    return (Path(path) / CONFIG).is_file() and (Path(path) / FRAME).is_file()


def _saved_scene_kind(run_dir: Path) -> str | None:
    """The kind of the scene a radiance run trained on, from its scene.json (None: no such file,
    or not readable: the layout upgrade then does without it)."""
    try:
        kind = read_json(run_dir / "scene.json").get("kind") if (run_dir / "scene.json").is_file() else None
    except (NgpError, AttributeError):
        return None
    return kind if isinstance(kind, str) else None


def read_run(run_dir: Path) -> RunInfo:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run directory")
    cfg = read_json(run_dir / CONFIG)
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT_VERSION:
        raise RunError(f"{run_dir / CONFIG}: not a run of this ngpkit version (config format "
                       f"{cfg.get('format') if isinstance(cfg, dict) else '?'}, expected {FORMAT_VERSION})")
    try:
        try:
            method = get_method(cfg["method"])
        except NgpError as exc:
            raise RunError(f"{run_dir / CONFIG}: method: {exc}") from None
        config = from_dict(method.config_cls, method.upgrade_saved_config(cfg["config"], _saved_scene_kind(run_dir)),
                           f"{run_dir / CONFIG}: config")
        preset, ablations = cfg.get("preset"), cfg.get("ablations") or []
        if not (preset is None or isinstance(preset, str)):
            raise RunError(f"{run_dir / CONFIG}: preset: expected a name or null, got {preset!r}")
        if not isinstance(ablations, list) or not all(isinstance(a, str) for a in ablations):
            raise RunError(f"{run_dir / CONFIG}: ablations: expected a list of names, got {ablations!r}")
        record = read_json(run_dir / FRAME)
        try:
            method.check_data_record(record)
        except NgpError as exc:
            raise RunError(f"{run_dir / FRAME}: {exc}") from None
        return RunInfo(method, config, record, preset, list(ablations))
    except KeyError as exc:
        raise RunError(f"{run_dir / CONFIG}: missing key {exc}") from exc
    except NgpError as exc:
        raise RunError(str(exc)) from exc
