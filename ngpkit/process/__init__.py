"""`ngp process`: photos, a video or a COLMAP model -> an instant-ngp scene (transforms.json,
sparse/0, points.ply, process.json) by in-process structure from motion with pycolmap.

Modules: frames (video -> sharpest frame per window), images (EXIF-upright copies, checks),
sfm (pycolmap features, matching, then the stages below), background (a turntable's still
background found and its matches dropped), mapping (incremental or global mapping, bounded time,
honest progress), quality (per-image pose quality, degenerate models), writer (COLMAP model ->
instant-ngp scene), report (process.json and the printed summary), pipeline (the three entry
points below, with the write-to-a-temporary-folder-then-rename guarantee), evaluate (pose errors
against known poses).
pycolmap is imported only where it is used, so importing this package is cheap.
"""

from __future__ import annotations


def __getattr__(name: str):
    if name in ("process_images", "process_video", "process_colmap"):
        from ngpkit.process import pipeline

        return getattr(pipeline, name)
    raise AttributeError(name)
