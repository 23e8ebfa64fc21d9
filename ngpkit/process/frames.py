"""Frames from a video for `ngp process video`: decode with imageio-ffmpeg (ffmpeg scales and
applies the rotation a phone stores), split the video into equal time windows and keep the
sharpest frame of each, sharpness being the variance of the Laplacian of the grey image (motion
blur and defocus flatten it). Only one frame per window is held in memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.ndimage import laplace

from ngpkit.errors import DatasetError

JPEG_QUALITY = 95


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image [0, 255]: larger is sharper."""
    grey = rgb[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return float(laplace(grey).var())


@dataclass(frozen=True)
class VideoFrame:
    """A kept frame: its file name, index in the video, time in seconds, sharpness."""

    name: str
    index: int
    time: float
    sharpness: float


def _scale_filter(max_side: int | None) -> list[str]:
    if not max_side:
        return []
    s = int(max_side)
    # min() never upscales; the aspect ratio is kept; ffmpeg evaluates this after auto-rotation.
    return ["-vf", f"scale='min({s},iw)':'min({s},ih)':force_original_aspect_ratio=decrease"]


MP4_BOXES = (b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide")  # what an MP4 / MOV file begins with


def _not_a_video(path: Path) -> str | None:
    """Why ffmpeg found no video in `path`, when its first bytes say: an empty file, or text (a
    file of words named like a video); None for anything that looks like a video container."""
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head:
        return "an empty file (0 bytes), not a video"
    if head[4:8] in MP4_BOXES:
        return None
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return None
    if all(c.isprintable() or c in "\n\r\t" for c in text):
        return "a text file, not a video"
    return None


def _open(path: Path, max_side: int | None):
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path), output_params=_scale_filter(max_side))
    try:
        meta = next(gen)
    except (OSError, RuntimeError, StopIteration, IndexError, ValueError) as exc:
        gen.close()
        what = _not_a_video(path)
        if what is not None:
            raise DatasetError(f"{path}: {what}") from None
        raise DatasetError(f"{path}: cannot decode the video ({str(exc).strip().splitlines()[0] if str(exc) else type(exc).__name__})") from None
    return gen, meta


def extract_frames(
    video: Path,
    dest: Path,
    frames: int | None = 100,
    fps: float | None = None,
    max_side: int | None = 1600,
    progress: bool = True,
) -> list[VideoFrame]:
    """Write the sharpest frame of each window of `video` into `dest` as frame_NNNNN.jpg.

    frames: the number of equal windows over the whole video (so at most that many frames), or
    fps: windows of 1/fps seconds; exactly one of them. max_side: the longest side of the frames
    written (smaller videos keep their size).
    """
    from ngpkit.progress import bar

    video = Path(video)
    if not video.is_file():
        raise DatasetError(f"{video}: no such video file")
    if (frames is None) == (fps is None):
        raise DatasetError("give exactly one of --frames and --fps")
    if (frames is not None and frames < 1) or (fps is not None and not fps > 0):
        raise DatasetError(f"--frames must be >= 1 and --fps > 0, got frames={frames} fps={fps}")
    gen, meta = _open(video, max_side)
    rate = float(meta.get("fps") or 0.0)
    duration = float(meta.get("duration") or 0.0)
    if not (rate > 0 and math.isfinite(rate)):
        rate = 30.0  # no frame rate in the header: window by frame count at a nominal rate
    if frames is not None:
        if not (duration > 0 and math.isfinite(duration)):
            import imageio_ffmpeg

            count, duration = imageio_ffmpeg.count_frames_and_secs(str(video))
            duration = duration or count / rate
        per_second = frames / max(duration, 1e-9)
        windows = frames
    else:
        per_second, windows = fps, None
    w, h = (int(v) for v in meta["size"])
    dest.mkdir(parents=True, exist_ok=True)
    best: dict[int, tuple[float, int, np.ndarray]] = {}
    kept: list[VideoFrame] = []
    total = int(round(duration * rate)) or None

    def flush(window: int) -> None:
        score, index, rgb = best.pop(window)
        name = f"frame_{len(kept) + 1:05d}.jpg"
        Image.fromarray(rgb).save(dest / name, "JPEG", quality=JPEG_QUALITY)
        kept.append(VideoFrame(name=name, index=index, time=index / rate, sharpness=score))

    index = -1
    try:
        for index, raw in enumerate(bar(gen, desc="frames", unit="frame", total=total, enabled=progress)):
            rgb = np.frombuffer(raw, dtype=np.uint8)
            if rgb.size != w * h * 3:
                raise DatasetError(f"{video}: frame {index} has {rgb.size} bytes, expected {w}x{h}x3")
            window = int(index / rate * per_second)
            if windows is not None:
                window = min(window, windows - 1)
            for old in [k for k in best if k < window]:
                flush(old)
            rgb = rgb.reshape(h, w, 3)
            score = sharpness(rgb)
            if window not in best or score > best[window][0]:
                best[window] = (score, index, rgb.copy())
    except (OSError, RuntimeError) as exc:
        raise DatasetError(f"{video}: cannot decode the video at frame {index + 1} ({str(exc).strip()[:200]})") from None
    finally:
        gen.close()
    for window in sorted(best):
        flush(window)
    if index < 0:
        raise DatasetError(f"{video}: the video has no decodable frames")
    return kept
