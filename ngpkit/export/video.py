"""Render a camera path of a trained radiance field to H.264 MP4 files or PNG frames.

Outputs are RGB, depth (colour-mapped with the same map and transparency rule as
`imsave.colorize_depth`, but with ONE depth range for the whole path, taken from the first
frame, so colours do not flicker from frame to frame) and opacity (grey). MP4s are written by
imageio-ffmpeg (libx264, yuv420p, even frame sizes: an odd size is padded by one replicated
row/column) into a temporary file (`.NAME.RANDOM.tmp.mp4`, an `ngpkit.temporaries` name: an
interrupted render removes it, and a killed one's is removed by the next) that is renamed into
place when the last frame is in.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import numpy as np

from ngpkit import temporaries
from ngpkit.cameras import Cameras
from ngpkit.errors import NgpError
from ngpkit.imsave import DepthColors, frame_images, save_png, to_uint8
from ngpkit.runio import temp_sibling

OUTPUTS = ("rgb", "depth", "opacity")


class Renderer(Protocol):
    def render_camera(self, cameras: Cameras, index: int, near: float, far: float) -> dict[str, np.ndarray]: ...


def parse_outputs(text: str) -> list[str]:
    """'rgb,depth' -> ['rgb', 'depth'] (each of OUTPUTS, no repeats)."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise NgpError(f"--outputs: give one or more of {', '.join(OUTPUTS)}")
    for name in names:
        if name not in OUTPUTS:
            raise NgpError(f"--outputs: unknown output '{name}' (choose from {', '.join(OUTPUTS)})")
    return list(dict.fromkeys(names))


class Mp4Writer:
    """Frames (H, W, 3) float in [0, 1] or uint8 -> H.264 MP4, atomically (temp file + rename)."""

    def __init__(self, path: Path, fps: float, quality: float = 8.0):
        self.path = Path(path)
        self.fps = float(fps)
        self.quality = quality
        self.frames = 0
        self._gen = None
        self._size: tuple[int, int] | None = None
        self._tmp = temp_sibling(self.path, suffix=".tmp.mp4")  # renamed over path by close()

    def write(self, frame: np.ndarray) -> None:
        import imageio_ffmpeg

        img = frame if frame.dtype == np.uint8 else to_uint8(frame)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        img = np.ascontiguousarray(img[..., :3])
        h, w = img.shape[:2]
        if h % 2 or w % 2:  # yuv420p halves the chroma resolution: sizes must be even
            img = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
            h, w = img.shape[:2]
        if self._gen is None:
            self._size = (w, h)
            self._gen = imageio_ffmpeg.write_frames(
                str(self._tmp), (w, h), fps=self.fps, codec="libx264", pix_fmt_out="yuv420p",
                quality=self.quality, macro_block_size=1, ffmpeg_log_level="error",
                output_params=["-movflags", "+faststart"])
            self._gen.send(None)
        elif (w, h) != self._size:
            raise NgpError(f"{self.path}: frame {self.frames} is {w}x{h}, earlier frames {self._size[0]}x{self._size[1]}")
        self._gen.send(img)
        self.frames += 1

    def close(self) -> Path:
        """Finish the file and move it into place."""
        if self._gen is None:
            self.abort()
            raise NgpError(f"{self.path}: no frames to write")
        self._gen.close()
        self._gen = None
        os.replace(self._tmp, self.path)
        temporaries.release(self._tmp)
        return self.path

    def abort(self) -> None:
        if self._gen is not None:
            try:
                self._gen.close()
            except Exception:  # the partial file is being discarded anyway
                pass
            self._gen = None
        self._tmp.unlink(missing_ok=True)
        temporaries.release(self._tmp)


def output_paths(out: Path, outputs: list[str]) -> dict[str, Path]:
    """Where each output goes: for 'X.mp4', rgb -> X.mp4 and others -> X_<name>.mp4; for a folder,
    PNG frames in <folder>/<name>/."""
    out = Path(out)
    if out.suffix.lower() == ".mp4":
        return {name: out if name == "rgb" else out.with_name(f"{out.stem}_{name}.mp4") for name in outputs}
    if out.suffix:
        raise NgpError(f"--out {out}: give a .mp4 file or a folder for PNG frames")
    return {name: out / name for name in outputs}


def render_path(task: Renderer, cameras: Cameras, near: np.ndarray, far: np.ndarray, out: Path,
                outputs: list[str], fps: float, progress: bool = True) -> dict[str, Path]:
    """Render every camera of `cameras` and write each output as an MP4 (out ends in .mp4) or as
    PNG frames (out is a folder). Returns the path written per output."""
    from ngpkit.progress import bar

    targets = output_paths(out, outputs)
    video = Path(out).suffix.lower() == ".mp4"
    writers = {name: Mp4Writer(p, fps) for name, p in targets.items()} if video else {}
    depth_colors = DepthColors()
    try:
        for k in bar(range(len(cameras)), desc="render", unit="frame", enabled=progress):  # lines in a log file
            rendered = task.render_camera(cameras, k, float(near[k]), float(far[k]))
            images = frame_images(rendered, outputs, depth_colors)
            for name, img in images.items():
                if video:
                    writers[name].write(img)
                else:
                    save_png(targets[name] / f"frame_{k:05d}.png", img)
        for w in writers.values():
            w.close()
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    return targets
