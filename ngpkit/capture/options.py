"""What `ngp capture` is asked to do: the input, the folder, and each stage's options, checked
before any work so that a bad value is one line naming the option."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ngpkit.errors import NgpError

DEFAULT_MINUTES = 10.0  # training's wall clock when neither --steps nor --max-minutes is given
DEFAULT_FRAMES = 100  # frames kept from a video (as `ngp process video`)
PREVIEW_SIDE = 540  # the video's longer side: a preview that costs minutes on a CPU
VIDEO_FRAMES = 60  # a 3-second loop: the video stage's minutes stay few beside training's
VIDEO_FPS = 20.0
MESH_RES = 256
MESH_THRESHOLD = 10.0
MESH_FACES = 50_000  # xatlas's time grows faster than the faces (lego: 27 s at 50,000, 202 s at 100,000)
TEXTURE_SIZE = 2048
MIN_PIECE = 0.01


@dataclass
class CaptureOptions:
    """The options of one `ngp capture`; see `ngp capture --help` for each."""

    source: Path
    out: Path
    max_minutes: float | None = None
    steps: int | None = None
    preset: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)  # --set KEY=VALUE of the training config
    frames: int | None = None  # video input: frames kept
    video_res: int = PREVIEW_SIDE
    video_frames: int = VIDEO_FRAMES
    video_fps: float = VIDEO_FPS
    mesh_res: int = MESH_RES
    mesh_threshold: float = MESH_THRESHOLD
    faces: int = MESH_FACES
    texture_size: int = TEXTURE_SIZE
    min_piece: float = MIN_PIECE
    lpips: bool = True
    device: str = "cpu"
    progress: bool = True

    @property
    def is_video(self) -> bool:
        return self.source.is_file()

    def limits(self) -> tuple[int | None, float | None]:
        """(steps, minutes) of training: --max-minutes alone or neither is time only (default
        DEFAULT_MINUTES); --steps alone is steps only."""
        if self.steps is None:
            return None, DEFAULT_MINUTES if self.max_minutes is None else self.max_minutes
        return self.steps, self.max_minutes


def _at_least(name: str, value: float | None, low: float) -> None:
    if value is not None and value < low:
        raise NgpError(f"--{name} must be at least {low:g}, got {value:g}")


def check_options(options: CaptureOptions) -> CaptureOptions:
    """The options with their paths resolved; NgpError naming the first bad one."""
    source, out = Path(options.source), Path(options.out)
    if not source.exists():
        raise NgpError(f"{source}: no such video file or folder of photos")
    if out.exists() and not out.is_dir():
        raise NgpError(f"--out {out}: exists and is not a folder; choose another --out")
    src, dst = source.resolve(), out.resolve()
    if dst == src or (source.is_dir() and src in dst.parents):
        raise NgpError(f"--out {out}: is or lies inside the input {source}; choose a folder outside it")
    if out.is_dir() and any(p.name != ".lock" for p in out.iterdir()) and not (out / "capture.json").is_file():
        raise NgpError(f"--out {out}: exists and holds no capture (capture.json); choose a new or empty folder")
    if options.frames is not None and not source.is_file():
        raise NgpError("--frames: picks frames of a video; the input is a folder of photos (all are used)")
    for name, value, low in (("steps", options.steps, 1), ("max-minutes", options.max_minutes, 1e-3),
                             ("frames", options.frames, 3), ("video-res", options.video_res, 16),
                             ("video-frames", options.video_frames, 1), ("video-fps", options.video_fps, 1e-3),
                             ("mesh-res", options.mesh_res, 16), ("faces", options.faces, 4),
                             ("texture-size", options.texture_size, 16)):
        _at_least(name, value, low)
    if options.texture_size > 16384:
        raise NgpError(f"--texture-size must be at most 16384, got {options.texture_size}")
    if not 0.0 <= options.min_piece <= 1.0:
        raise NgpError(f"--min-piece is a fraction of the largest piece, in [0, 1]; got {options.min_piece}")
    return dataclasses.replace(options, source=Path(os.path.abspath(source)), out=Path(os.path.abspath(out)))
