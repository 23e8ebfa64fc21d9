"""Helpers shared by the commands: reopening a radiance run, the default device."""

from __future__ import annotations

from pathlib import Path

import torch

from ngpkit.errors import NgpError

DEVICE_HELP = "torch device (default: cuda when available, else cpu)"


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def open_radiance_run(run: Path, data: Path | None, device: str, command: str):
    """(task, scene in the method's frame) of a NeRF / Instant-NGP run; a clear error for other methods."""
    from ngpkit.runs import open_run

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise NgpError(f"--device {device}: no CUDA GPU is available here (use --device cpu)")
    opened = open_run(run, data, device, images=False)  # cameras from RUN/scene.json: no pixels needed
    if opened.info.method.family != "radiance":
        name = opened.info.method.name
        raise NgpError(f"{run}: `ngp {command}` works on radiance fields; this is a {name} run (see `ngp {name} --help`)")
    return opened.task, opened.scene
