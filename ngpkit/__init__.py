"""ngpkit: neural graphics primitives (NeRF, Instant-NGP, image and SDF fitting) in PyTorch.

The Python API (README, "Python API"), imported on first use so `import ngpkit` stays light:

- `load_scene(path)`: any registered dataset format -> `Scene` (cameras, images, splits, semantics);
- `get_method(name)`, `build_config(method, preset, ablations, overrides)`: a method and its config tree;
- `start_session(method, config, run_dir)` -> a session whose `fit()` trains and writes the run;
- `open_run(run_dir)` -> the trained task (`task.render_view(scene, i)`: rgb, depth, opacity) and scene;
- `evaluate(run_dir, split="auto")`: the evaluation protocol, recorded in the run's report;
- `write_report(run_dir)`: RUN/report.md and report.json.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_API = {
    "load_scene": ("ngpkit.data", "load_scene"),
    "get_method": ("ngpkit.tasks", "get_method"),
    "build_config": ("ngpkit.tasks", "build_config"),
    "start_session": ("ngpkit.runs", "start_session"),
    "resume_session": ("ngpkit.runs", "resume_session"),
    "open_run": ("ngpkit.runs", "open_run"),
    "evaluate": ("ngpkit.report", "evaluate_run"),
    "write_report": ("ngpkit.report", "write_report"),
}
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        module, attr = _API[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'ngpkit' has no attribute {name!r}")
