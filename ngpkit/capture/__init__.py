"""`ngp capture`: a video or a folder of photos to a trained scene and a page that shows it, in one
command: process -> train -> eval (when views are held out) -> video -> textured mesh -> DIR/index.html.

Modules: options (what is asked, checked before any work), record (DIR/capture.json: finished
stages, their inputs and outputs), stages (each stage calling its command's function in-process),
pipeline (the stages in order, skipping finished ones, one display over them), page (index.html),
and glb_viewer.js (the page's own WebGL viewer of the textured GLB, a package data file).
"""

from __future__ import annotations

from ngpkit.capture.options import CaptureOptions
from ngpkit.capture.pipeline import run_capture
from ngpkit.capture.stages import CaptureInterrupted

__all__ = ["CaptureInterrupted", "CaptureOptions", "run_capture"]
