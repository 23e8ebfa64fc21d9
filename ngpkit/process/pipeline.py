"""`ngp process` end to end: photos, a video or an existing COLMAP model -> an instant-ngp scene.

Everything is written into a temporary folder beside --out that is renamed into place at the
end, so a failed or interrupted run never leaves a scene that looks complete; an existing
non-empty --out is replaced only with force=True (and only once the new scene is complete).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ngpkit import temporaries
from ngpkit.errors import DatasetError, NgpError
from ngpkit.process.images import MIN_IMAGES, camera_groups, list_images, prepare_images
from ngpkit.process.report import STAGES, build_report
from ngpkit.process.sfm import ADVICE, SfmOptions, run_sfm
from ngpkit.process.writer import IMAGES_DIR, write_scene
from ngpkit.runio import temp_sibling, write_json

WORK_DIR = ".work"  # scratch inside the temporary scene (COLMAP database), removed before the rename


def check_out(out: Path, force: bool, inputs: list[Path]) -> None:
    """Refuse an --out that is a file, is non-empty without force, or holds or is an input."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NgpError(f"{out}: exists and is not a folder")
    resolved = out.resolve()
    for src in inputs:
        src = Path(src).resolve()
        if src == resolved or resolved in src.parents:
            raise NgpError(f"{out}: would replace the input {src}; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise NgpError(f"{out}: exists and is not empty; pass --force to replace it")


@contextmanager
def staged_scene(out: Path) -> Iterator[Path]:
    """Yield a temporary folder beside `out` (`.SCENE.RANDOM.tmp`, an `ngpkit.temporaries` name: an
    interrupted run removes it, and a killed run's is removed by the next); on success it replaces
    `out`, on error it is removed."""
    out = Path(out)
    tmp = temp_sibling(out, suffix=".tmp", directory=True)
    try:
        yield tmp
        old = None
        if out.exists():
            old = temp_sibling(out, suffix=".old", directory=True)
            os.replace(out, old / "scene")
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        temporaries.release(tmp)


def keep_signal_handlers() -> None:
    """Put back Python's SIGINT / SIGTERM handlers (`ngp`'s: stop, remove the temporaries, exit
    130) over the failure handler pycolmap's logging library installs when it is loaded, which
    turns SIGTERM into a stack dump."""
    import signal

    import pycolmap  # noqa: F401  (loading it installs that handler)

    for signum in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(signum)
        if handler is not None:
            signal.signal(signum, handler)


def check_registered(source: Path, names: list[str], rec, min_registered: float) -> None:
    """Too few registered images is an error naming them and what to try; some missing, a warning."""
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    missing = [n for n in names if n not in registered]
    if not missing:
        return
    listed = ", ".join(missing[:8]) + (f" and {len(missing) - 8} more" if len(missing) > 8 else "")
    need = max(MIN_IMAGES, math.ceil(min_registered * len(names)))
    text = f"{source}: {len(registered)} of {len(names)} images registered; not registered: {listed}"
    if len(registered) < need:
        raise DatasetError(f"{text}; {ADVICE} (or lower --min-registered, now {min_registered:g})")
    warnings.warn(f"{text}; they are left out of transforms.json", stacklevel=2)


def _timed(seconds: dict, stage: str):
    class _Timer:
        def __enter__(self):
            self.start = time.perf_counter()

        def __exit__(self, *exc):
            seconds[stage] = seconds.get(stage, 0.0) + time.perf_counter() - self.start

    return _Timer()


@contextmanager
def _collect_warnings() -> Iterator[list]:
    """Record warnings (the yielded list fills as they come, for process.json) and re-issue them
    once the run is over."""
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield caught
    finally:
        for w in caught:
            warnings.warn(str(w.message), stacklevel=3)


def _messages(caught: list) -> list[str]:
    return [str(w.message) for w in caught]


def _warn_quality(result) -> None:
    """The warnings of the model's quality section and of a still background, for process.json."""
    from ngpkit.process.background import is_still_background
    from ngpkit.process.quality import warnings_of

    still = result.static_background
    if still.get("removed"):
        warnings.warn(
            f"{still['images_with_static_keypoints']} of {still['images']} images share a background that stays still "
            f"while the subject turns (a turntable, or crops of a fixed camera's frames): it carries most matches of "
            f"{still['no_parallax_pairs']} of {still['verified_pairs']} image pairs; its matches ({still['removed_matches']}) "
            "were dropped (--static-background keep keeps them)",
            stacklevel=2,
        )  # fmt: skip
    elif still and is_still_background(still):
        warnings.warn(
            f"{still['images_with_static_keypoints']} of {still['images']} images share a background that stays still "
            f"while the subject turns (it carries most matches of {still['no_parallax_pairs']} of "
            f"{still['verified_pairs']} image pairs) and its matches were kept (--static-background keep): the poses "
            "may mix the background's motion with the subject's",
            stacklevel=2,
        )  # fmt: skip
    for attempt in result.attempts:
        if attempt["stopped_at_time_limit"]:
            warnings.warn(
                f"the {attempt['mapper']} mapper stopped at its time limit (--mapper-seconds) with {attempt['images']} "
                "images in its largest model",
                stacklevel=2,
            )  # fmt: skip
    for text in warnings_of(result.quality):
        warnings.warn(text, stacklevel=2)


def _finish(command, source, out, tmp, given, result, seconds, found, **extra) -> dict:
    _warn_quality(result)
    with _timed(seconds, "write"):
        written = write_scene(result.reconstruction, tmp)
        shutil.rmtree(tmp / WORK_DIR, ignore_errors=True)
    seconds.update({k: v for k, v in result.seconds.items()})
    seconds = {k: seconds[k] for k in STAGES if k in seconds}
    report = build_report(
        command, source, out, given, result.reconstruction, seconds,
        matcher=result.matcher, camera_model=result.camera_model, pairs=result.pairs,
        verified_pairs=result.verified_pairs, mean_keypoints=round(result.mean_keypoints, 1),
        model_sizes=result.model_sizes, mapper=result.mapper, mapping_attempts=result.attempts,
        static_background=result.static_background, aabb_scale=written["transforms"]["aabb_scale"],
        world_from_colmap=written["world_from_colmap"].tolist(), warnings=_messages(found),
        quality=result.quality, **extra,
    )  # fmt: skip
    write_json(tmp / "process.json", report)
    return report


def process_images(
    source: Path, out: Path, options: SfmOptions | None = None, force: bool = False,
    min_registered: float = 0.5, progress: bool = True,
) -> dict:  # fmt: skip
    """Photos in the folder `source` -> an instant-ngp scene in `out`; returns the report."""
    keep_signal_handlers()
    options = options or SfmOptions()
    source, out = Path(source), Path(out)
    paths = list_images(source)
    check_out(out, force, [source])
    seconds: dict[str, float] = {}
    with _collect_warnings() as found, staged_scene(out) as tmp:
        with _timed(seconds, "images"):
            images = prepare_images(paths, tmp / IMAGES_DIR, options.single_camera, progress)
        names = [im.name for im in images]
        groups = camera_groups(images, options.single_camera)
        result = run_sfm(tmp / IMAGES_DIR, groups, tmp / WORK_DIR, options, False, progress, source)
        check_registered(source, names, result.reconstruction, min_registered)
        report = _finish("images", source, out, tmp, names, result, seconds, found, options=options, min_registered=min_registered)
    report["warnings"] = _messages(found)
    return report


def process_video(
    video: Path, out: Path, frames: int | None = 100, fps: float | None = None, max_side: int = 1600,
    options: SfmOptions | None = None, force: bool = False, min_registered: float = 0.5, progress: bool = True,
) -> dict:  # fmt: skip
    """A video -> its sharpest frame per window -> an instant-ngp scene in `out` (one camera,
    sequential matching unless options say otherwise); returns the report."""
    from ngpkit.process.frames import extract_frames

    keep_signal_handlers()
    options = dataclasses.replace(options or SfmOptions(), single_camera=True, max_side=max_side)
    video, out = Path(video), Path(out)
    if not video.is_file():
        raise DatasetError(f"{video}: no such video file")
    check_out(out, force, [video])
    seconds: dict[str, float] = {}
    with _collect_warnings() as found, staged_scene(out) as tmp:
        with _timed(seconds, "frames"):
            kept = extract_frames(video, tmp / IMAGES_DIR, frames=frames, fps=fps, max_side=max_side, progress=progress)
        if len(kept) < MIN_IMAGES:
            raise DatasetError(f"{video}: only {len(kept)} frame(s) kept; need {MIN_IMAGES} or more (raise --frames or --fps)")
        names = [f.name for f in kept]
        result = run_sfm(tmp / IMAGES_DIR, [names], tmp / WORK_DIR, options, True, progress, video)
        check_registered(video, names, result.reconstruction, min_registered)
        report = _finish(
            "video", video, out, tmp, names, result, seconds, found, options=options, min_registered=min_registered,
            frames=[dataclasses.asdict(f) for f in kept],
        )  # fmt: skip
    report["warnings"] = _messages(found)
    return report


def read_model(model_dir: Path):
    """A pycolmap Reconstruction from a COLMAP model folder (.bin or .txt; sparse/0 below it is
    found too)."""
    import pycolmap

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise DatasetError(f"{model_dir}: no such COLMAP model folder")
    for folder in (model_dir, model_dir / "sparse" / "0", model_dir / "0"):
        if any((folder / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            try:
                return folder, pycolmap.Reconstruction(folder)
            except (ValueError, RuntimeError) as exc:
                raise DatasetError(f"{folder}: unreadable COLMAP model ({exc})") from None
    raise DatasetError(f"{model_dir}: no COLMAP model (cameras, images, points3D as .bin or .txt)")


def _copy_model_images(rec, images_dir: Path, dest: Path) -> list[str]:
    """Copy the registered images of `rec` from `images_dir` into `dest` as they are (COLMAP saw
    them unrotated), checking that each exists and has its camera's size."""
    from ngpkit.data.images import image_size

    names = sorted(rec.image(i).name for i in rec.reg_image_ids())
    for name in names:
        src = Path(images_dir) / name
        if not src.is_file():
            raise DatasetError(f"{src}: missing (the COLMAP model registers {name})")
        cam = rec.camera(rec.find_image_with_name(name).camera_id)
        size = image_size(src)
        if size != (cam.width, cam.height):
            raise DatasetError(f"{src}: is {size[0]}x{size[1]} but its COLMAP camera {cam.camera_id} is {cam.width}x{cam.height}")
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dest / name)
    return names


def process_colmap(model_dir: Path, images_dir: Path, out: Path, force: bool = False) -> dict:
    """An existing COLMAP model and its images -> the same scene `process images` writes."""
    keep_signal_handlers()
    folder, rec = read_model(model_dir)
    if not Path(images_dir).is_dir():
        raise DatasetError(f"{images_dir}: no such images folder")
    if rec.num_reg_images() < MIN_IMAGES:
        raise DatasetError(f"{folder}: the model registers {rec.num_reg_images()} images; need {MIN_IMAGES} or more")
    out = Path(out)
    check_out(out, force, [Path(images_dir), folder])
    seconds: dict[str, float] = {}
    with _collect_warnings() as found, staged_scene(out) as tmp:
        with _timed(seconds, "images"):
            _copy_model_images(rec, Path(images_dir), tmp / IMAGES_DIR)
        with _timed(seconds, "write"):
            written = write_scene(rec, tmp)
        given = sorted(rec.image(i).name for i in rec.images)
        report = build_report(
            "colmap", folder, out, given, rec, seconds, images=str(images_dir), camera_model="from the model",
            aabb_scale=written["transforms"]["aabb_scale"],
            world_from_colmap=written["world_from_colmap"].tolist(), warnings=_messages(found),
        )  # fmt: skip
        write_json(tmp / "process.json", report)
    report["warnings"] = _messages(found)
    return report
