"""The stages of `ngp capture`, each a call of the function its own command runs: process
(`ngp process video|images`), train (`ngp train`), eval (`ngp eval`), video (`ngp render
--path orbit|spiral`), mesh (`ngp export mesh --texture --format glb`) and the page.

Each stage says what it depends on (`inputs`: options and the tokens of earlier stages, see
`ngpkit.capture.record`) and does its work, returning the files it made (relative to the
capture folder) and a summary for the record and the page. Each writes its outputs whole or
not at all: the scene into a temporary folder renamed at the end, the run as training does
(resumable from its checkpoint), the video, mesh and page files to temporaries renamed into
place; the evaluation folder is removed before it is written again.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ngpkit.capture.options import DEFAULT_FRAMES, CaptureOptions
from ngpkit.capture.record import CaptureRecord
from ngpkit.errors import NgpError

SCENE, RUN, EVAL, VIDEO, VIDEO_CAMERAS, MESH = "scene", "run", "eval", "video.mp4", "video.cameras.json", "mesh.glb"
UNLIMITED_STEPS = 10**9  # --max-minutes alone: time is training's only limit (as `ngp train`)


class CaptureInterrupted(Exception):
    """Training stopped for a signal; its checkpoint is saved and a rerun resumes it."""


@dataclass
class Capture:
    """One capture in progress: its options, folder and record."""

    options: CaptureOptions
    folder: Path
    record: CaptureRecord
    started: float = field(default_factory=time.perf_counter)


@dataclass
class Done:
    outputs: list[str]
    summary: dict[str, Any]


@dataclass(frozen=True)
class Stage:
    name: str
    inputs: Callable[[Capture], dict]
    run: Callable[[Capture, bool], Done]  # (capture, resumable: started before with the same resume key)
    resume_key: Callable[[dict], dict] = lambda inputs: inputs
    # capture options named differently from the options the stage's own command names in its errors
    renames: tuple[tuple[str, str], ...] = ()
    describe: Callable[[dict], str] = lambda summary: ""


def source_files(source: Path) -> list[list[Any]]:
    """[name, size, mtime_ns] of the video, or of every file directly in the photo folder."""
    paths = [source] if source.is_file() else sorted(p for p in source.iterdir() if p.is_file())
    return [[p.name, st.st_size, st.st_mtime_ns] for p in paths for st in [p.stat()]]


def print_warnings(caught: list) -> None:
    """The warnings a stage raised as `ngp: warning:` lines (a library's unclosed files left out)."""
    for text in dict.fromkeys(str(w.message) for w in caught if not issubclass(w.category, ResourceWarning)):
        print(f"ngp: warning: {text}", file=sys.stderr, flush=True)


# --- process ------------------------------------------------------------------------------------
def process_inputs(cap: Capture) -> dict:
    o = cap.options
    return {"source": str(o.source), "kind": "video" if o.is_video else "photos", "files": source_files(o.source),
            "frames": (o.frames or DEFAULT_FRAMES) if o.is_video else None}


def run_process(cap: Capture, resumable: bool) -> Done:
    from ngpkit.process.pipeline import process_images, process_video

    o = cap.options
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            if o.is_video:
                report = process_video(o.source, cap.folder / SCENE, frames=o.frames or DEFAULT_FRAMES, force=True,
                                       progress=o.progress)
            else:
                report = process_images(o.source, cap.folder / SCENE, force=True, progress=o.progress)
        finally:
            print_warnings(caught)
    return Done([SCENE], {"images_given": report["images_given"], "images_registered": report["images_registered"],
                          "from": "video" if o.is_video else "photos", "warnings": report.get("warnings", [])})


# --- train --------------------------------------------------------------------------------------
def train_inputs(cap: Capture) -> dict:
    steps, minutes = cap.options.limits()
    return {"after": cap.record.token("process"), "preset": cap.options.preset, "set": cap.options.settings,
            "steps": steps, "max_minutes": minutes}


def train_setup(inputs: dict) -> dict:
    """What a training run is, apart from its limits: a run started on it may be resumed."""
    return {k: inputs[k] for k in ("after", "preset", "set")}


def _limit_overrides(o: CaptureOptions) -> dict:
    steps, minutes = o.limits()
    return {"loop.steps": UNLIMITED_STEPS if steps is None else steps, "loop.max_minutes": minutes,
            "loop.progress": o.progress}


def _fits_limits(run: Path, o: CaptureOptions) -> bool:
    """Whether the run's checkpoint is within the limits asked for now (so resuming it trains to
    them; a run past them is trained afresh)."""
    from ngpkit.clock import checkpoint_seconds
    from ngpkit.runio import CHECKPOINT, load_checkpoint

    if not (run / CHECKPOINT).is_file():
        return False
    try:
        state = load_checkpoint(run)
    except NgpError:
        return False
    steps, minutes = o.limits()
    return (steps is None or int(state["step"]) <= steps) and \
        (minutes is None or checkpoint_seconds(state) <= minutes * 60.0)


def run_train(cap: Capture, resumable: bool) -> Done:
    from ngpkit.report import write_report
    from ngpkit.runs import resume_session, start_session
    from ngpkit.tasks import build_config, get_method

    o, run = cap.options, cap.folder / RUN
    limits = _limit_overrides(o)
    if resumable and _fits_limits(run, o):
        print(f"resuming the training run {run} from its checkpoint", flush=True)
        session = resume_session(run, o.device, limits)
    else:
        method = get_method("ngp")
        config = build_config(method, o.preset, [], {**o.settings, "data.path": str(cap.folder / SCENE), **limits})
        session = start_session(method, config, run, o.device, o.preset, force=True)
    print(f"run: {run}  method: ngp  views: {len(session.scene.train_indices())} train", flush=True)
    summary = session.fit()
    if not summary:
        raise CaptureInterrupted(session.trainer.interrupted_by or "Ctrl-C")
    write_report(run)
    keep = ("step", "train_seconds", "wall_seconds", "psnr", "split", "views", "downscale")
    return Done([RUN], {k: summary[k] for k in keep if k in summary})


# --- eval ---------------------------------------------------------------------------------------
def after_train(cap: Capture) -> dict:
    return {"after": cap.record.token("train")}


def eval_inputs(cap: Capture) -> dict:
    return {**after_train(cap), "lpips": cap.options.lpips}


def run_eval(cap: Capture, resumable: bool) -> Done:
    from ngpkit.evaluation import held_out
    from ngpkit.report import evaluate_run
    from ngpkit.runs.scene_file import read_scene

    o, run, out = cap.options, cap.folder / RUN, cap.folder / EVAL
    scene = read_scene(run)
    if scene is None or not held_out(scene).honest:
        return Done([], {"skipped": "the scene holds no views out"})
    shutil.rmtree(out, ignore_errors=True)  # no stale views of an earlier evaluation left beside the new ones
    result = evaluate_run(run, "auto", 1, None, out, o.lpips, True, o.device)
    views = [{k: v.get(k) for k in ("name", "psnr", "ssim", "lpips")} for v in result["views"]]
    return Done([EVAL], {"split": result["split"], "label": result["label"], "views": len(views),
                         "mean": result["mean"], "views_scored": views, "folder": EVAL, "step": result.get("step")})


def describe_eval(summary: dict) -> str:
    from ngpkit.evaluation import views_named

    if "skipped" in summary:
        return summary["skipped"]
    m = summary["mean"]
    shown = "  ".join(f"{name} {m[key]:.{digits}f}" for name, key, digits in
                      (("PSNR", "psnr", 2), ("SSIM", "ssim", 4), ("LPIPS", "lpips", 4)) if m.get(key) is not None)
    return f"{summary['views']} {views_named(summary['label'])}: {shown}"


# --- video --------------------------------------------------------------------------------------
def video_inputs(cap: Capture) -> dict:
    o = cap.options
    return {**after_train(cap), "res": o.video_res, "frames": o.video_frames, "fps": o.video_fps}


def open_trained(cap: Capture):
    """(task, scene) of the capture's run, from RUN/scene.json (no images read)."""
    from ngpkit.runs import open_run

    opened = open_run(cap.folder / RUN, None, cap.options.device, images=False)
    return opened.task, opened.scene


def run_video(cap: Capture, resumable: bool) -> Done:
    from ngpkit.cameras.path_file import save_camera_path
    from ngpkit.cameras.paths import make_path, path_bounds
    from ngpkit.export.video import render_path

    o = cap.options
    task, scene = open_trained(cap)
    rig = scene.rig()
    kind = "spiral" if rig.forward_facing else "orbit"  # the path the scene calls for
    side = min(o.video_res, max(rig.reference_size()))  # a preview, never above the training resolution
    cameras, fps = make_path(kind, rig, o.video_frames, None, None, side, None, None, o.video_fps, even=True)
    near, far = path_bounds(rig, cameras)
    start = time.perf_counter()
    render_path(task, cameras, near, far, cap.folder / VIDEO, ["rgb"], fps, progress=o.progress)
    seconds = time.perf_counter() - start
    save_camera_path(cap.folder / VIDEO_CAMERAS, cameras, rig, fps)
    return Done([VIDEO, VIDEO_CAMERAS], {
        "file": VIDEO, "cameras": VIDEO_CAMERAS, "path": kind, "frames": len(cameras), "fps": fps,
        "width": int(cameras.width[0]), "height": int(cameras.height[0]),
        "seconds_per_frame": round(seconds / len(cameras), 3)})


# --- mesh ---------------------------------------------------------------------------------------
def mesh_inputs(cap: Capture) -> dict:
    o = cap.options
    return {**after_train(cap), "res": o.mesh_res, "threshold": o.mesh_threshold, "faces": o.faces,
            "texture_size": o.texture_size, "min_piece": o.min_piece}


def run_mesh(cap: Capture, resumable: bool) -> Done:
    from ngpkit.export.geometry import export_textured_mesh, mesh_needs
    from ngpkit.memory import check_needs

    o = cap.options
    check_needs(mesh_needs(o.mesh_res), f"the mesh at --mesh-res {o.mesh_res}", "cpu",
                hint="lower --mesh-res (each halving needs 1/8 of the memory)")
    task, _ = open_trained(cap)
    _, dropped, faces = export_textured_mesh(task, cap.folder / MESH, o.mesh_res, o.mesh_threshold, o.min_piece,
                                             o.faces, o.texture_size)
    return Done([MESH], {"file": MESH, "faces": faces, "texture_size": o.texture_size, "pieces_dropped": dropped,
                         "bytes": os.path.getsize(cap.folder / MESH)})


# --- page ---------------------------------------------------------------------------------------
def page_inputs(cap: Capture) -> dict:
    return {name: cap.record.token(name) for name in ("process", "train", "eval", "video", "mesh")}


def run_page(cap: Capture, resumable: bool) -> Done:
    from ngpkit.capture.page import write_index

    r = cap.record
    processed, train, evaluation = r.summary("process"), r.summary("train"), r.summary("eval")
    evaluation = None if "skipped" in evaluation else evaluation
    source = cap.options.source
    summary = (f"{processed.get('images_registered', '?')} of {processed.get('images_given', '?')} "
               f"{'video frames' if processed.get('from') == 'video' else 'photos'} posed from {source.name}; "
               f"Instant-NGP, {train.get('step', 0):,} steps; ngp capture, {time.strftime('%Y-%m-%d %H:%M')}")
    stages = [(name, r.seconds(name)) for name in ("process", "train", "eval", "video", "mesh")]
    total = sum(s for _, s in stages if s is not None)
    generic = source.is_dir() and source.name.lower() in ("images", "photos", "frames")  # fox/images: "fox"
    title = source.parent.name if generic else source.stem or source.name
    files = write_index(cap.folder, title, summary, train, evaluation, r.summary("video"),
                        r.summary("mesh"), stages, total)
    return Done([str(p.relative_to(cap.folder)) for p in files], {"file": files[0].name})


STAGES = (
    Stage("process", process_inputs, run_process,
          describe=lambda s: f"{s['images_registered']} of {s['images_given']} images posed"),
    Stage("train", train_inputs, run_train, resume_key=train_setup,
          describe=lambda s: f"{s['step']:,} steps in {s['wall_seconds'] / 60:.1f} min"
                             + (f", validation PSNR {s['psnr']:.2f}" if s.get("psnr") is not None else "")),
    Stage("eval", eval_inputs, run_eval, describe=describe_eval),
    Stage("video", video_inputs, run_video, renames=(("--res", "--video-res"), ("--frames", "--video-frames"),
                                                     ("--fps", "--video-fps")),
          describe=lambda s: f"{s['path']}, {s['frames']} frames of {s['width']}x{s['height']}"),
    Stage("mesh", mesh_inputs, run_mesh, renames=(("--threshold", "--mesh-threshold"), ("--res", "--mesh-res")),
          describe=lambda s: f"{s['faces']:,} faces, {s['texture_size']}^2 texture"),
    Stage("page", page_inputs, run_page, describe=lambda s: s["file"]),
)
