"""Run directories: one layout for every method, creating, reopening and training runs.

RUN/config.json (method, preset, ablations, the whole config tree, versions), RUN/frame.json
(what the method keeps about its data to reopen without recomputing it: the scene normalisation,
the image size, the mesh normalisation), RUN/checkpoint.pt, RUN/metrics.jsonl, RUN/metrics.json,
RUN/report.md and renders (docs/design.md, "Runs").
"""

from ngpkit.runs.layout import RunInfo, is_run, read_run, write_run
from ngpkit.runs.open import OpenRun, open_run, reopen_with_render_settings
from ngpkit.runs.pipeline import TrainSession, new_run_dir, resume_session, start_session

__all__ = ["OpenRun", "RunInfo", "TrainSession", "is_run", "new_run_dir", "open_run", "read_run", "reopen_with_render_settings", "resume_session", "start_session",
           "write_run"]
