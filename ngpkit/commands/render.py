"""`ngp render`: render a split's views of a trained run (RGB, depth and opacity images), or a
camera path (orbit, spiral, spline through training views, JSON file) to MP4 / PNG frames."""

from __future__ import annotations

import argparse
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ngpkit.commands.common import add_device, add_render_settings, open_radiance_run, reject, render_settings
from ngpkit.commands.parallel import add_nproc, start
from ngpkit.errors import NgpError

if TYPE_CHECKING:
    from ngpkit.distributed import Comm


def register(subparsers) -> None:
    p = subparsers.add_parser("render", help="render views or a camera-path video of a trained run",
                              description="Render RGB, depth (colour-mapped) and opacity images for a split, or "
                                          "with --path a camera path to MP4 (H.264) or PNG frames.")
    p.add_argument("run", type=Path, help="run directory (its cameras are kept in RUN/scene.json: the dataset is "
                                          "not read)")
    p.add_argument("--data", type=Path, help="another copy of the same scene, to render its cameras (default: the "
                                             "run's)")
    p.add_argument("--out", type=Path, help="without --path: the folder for the images (default RUN/render_<split>); "
                                            "with --path: a .mp4 file, or a folder for PNG frames (default "
                                            "RUN/render_<path>.mp4)")
    add_device(p)
    add_nproc(p, "views or frames")
    p.add_argument("--outputs", help="comma-separated: rgb,depth,opacity (default rgb with --path, all three "
                                     "without)")
    p.add_argument("--views", help="without --path: positions in the split to render, e.g. 0,3,5; "
                                   "--path interp: training views to pass through")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (or progress lines in a log)")
    add_render_settings(p)
    s = p.add_argument_group("views of a split (without --path)")
    s.add_argument("--split", help="split whose cameras to render (default test)")
    s.add_argument("--every", type=int, help="render every K-th view of the split (default 1)")
    g = p.add_argument_group("camera paths")
    g.add_argument("--path", help="orbit | spiral (forward-facing scenes) | interp | file")
    g.add_argument("--camera-path", type=Path, help="camera-path JSON for --path file (format: README)")
    g.add_argument("--frames", type=int, help="number of frames (default 120; file: as the file's keyframes)")
    g.add_argument("--width", type=int, help="frame width (with --height; default: the training resolution)")
    g.add_argument("--height", type=int, help="frame height (with --width)")
    g.add_argument("--res", type=int, help="longer side of the frame, keeping the training aspect (default: the "
                                           "training resolution)")
    g.add_argument("--fps", type=float, help="frames per second (default 30 or the file's)")
    g.add_argument("--allow-many-frames", action="store_true",
                   help=f"render a path of more than {MAX_PATH_FRAMES:,} frames (refused without it)")
    p.set_defaults(func=run)


PATH_ONLY = ["camera_path", "frames", "width", "height", "res", "fps", "allow_many_frames"]
MAX_PATH_FRAMES = 100_000  # 55 minutes of video at 30 fps; more needs --allow-many-frames
# bytes a frame takes on disk, per pixel and output: H.264 at the writer's quality, or a PNG frame
FRAME_BYTES_PER_PIXEL = {"mp4": 0.2, "png": 2.0}


def check_options(args: argparse.Namespace) -> None:
    """Options the chosen mode would ignore are errors, before anything is loaded."""
    if args.path is None:
        reject(args, PATH_ONLY, "camera-path options: they apply only with --path (a split is rendered with its "
                                "own cameras at the training resolution)")
        return
    reject(args, ["split", "every"], f"choose views of a split; with --path {args.path} the cameras come from the "
                                     "path")
    if args.path != "file":
        reject(args, ["camera_path"], f"is read only with --path file, not --path {args.path}")
    if args.path in ("orbit", "spiral"):
        reject(args, ["views"], f"picks the training views of --path interp; --path {args.path} does not use it")


def run(args: argparse.Namespace) -> int:
    check_options(args)
    launched, comm = start(args, ["render"])
    if launched is not None:
        return launched
    if args.path is not None:
        args.outputs = args.outputs or "rgb"
        return run_path(args, comm)
    from ngpkit.export.video import parse_outputs
    from ngpkit.imsave import save_depth_png, save_png
    from ngpkit.progress import bar

    split, every = args.split or "test", 1 if args.every is None else args.every
    if every < 1:
        raise NgpError(f"--every must be at least 1, got {every}")
    outputs = parse_outputs(args.outputs or "rgb,depth,opacity")
    views = parse_views(args.views)
    task, scene = open_radiance_run(args.run, args.data, args.device, "render", render_settings(args))
    indices = select_views(scene.split_indices(split), split, views, every)
    out_dir = args.out or args.run / f"render_{split}"
    # data-parallel workers render their share of the views; rank 0 writes them all
    renders = comm.sharded_map(lambda i: task.render_view(scene, i), indices)
    for index, out in bar(renders, desc="render", unit="view", enabled=not args.no_progress and comm.is_main,
                          total=len(indices)):
        stem = scene.names[index].replace("/", "_")
        if "rgb" in outputs:
            save_png(out_dir / f"{stem}.png", out["rgb"])
        if "depth" in outputs:
            save_depth_png(out_dir / f"{stem}_depth.png", out["depth"], out["opacity"])
        if "opacity" in outputs:
            save_png(out_dir / f"{stem}_opacity.png", out["opacity"])
    print(f"rendered {len(indices)} views ({', '.join(outputs)}) to {out_dir}")
    return 0


def parse_views(text: str | None) -> list[int] | None:

    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise NgpError(f"--views expects comma-separated integers, got '{text}'") from None


def select_views(split: Sequence[int], split_name: str, views: list[int] | None, every: int) -> list[int]:
    """Scene indices to render: the split's views at the given positions, else every `every`-th."""

    if views is None:
        return [int(i) for i in split[:: max(every, 1)]]
    bad = [v for v in views if not 0 <= v < len(split)]
    if bad:
        raise NgpError(f"--views {bad} outside the {split_name} split, which has {len(split)} views (0..{len(split) - 1})")
    return [int(split[v]) for v in views]


def run_path(args: argparse.Namespace, comm: Comm) -> int:
    import time

    from ngpkit.cameras.path_file import save_camera_path
    from ngpkit.cameras.paths import DEFAULT_FPS, DEFAULT_FRAMES, PATH_KINDS, make_path, output_size, path_bounds
    from ngpkit.export.video import parse_outputs, render_path

    if args.path not in PATH_KINDS:  # before loading anything
        raise NgpError(f"unknown camera path '{args.path}' (choose from {', '.join(PATH_KINDS)})")
    outputs = parse_outputs(args.outputs)
    views = parse_views(args.views)
    out = args.out or args.run / f"render_{args.path}.mp4"
    video = Path(out).suffix.lower() == ".mp4"
    if args.frames is not None:
        check_frame_count(args.frames, args.allow_many_frames)
    task, scene = open_radiance_run(args.run, args.data, args.device, "render", render_settings(args))
    rig = scene.rig()
    estimated = None
    if args.path != "file":  # the frames and their size are known before any pose is sampled
        w, h = output_size(rig, args.width, args.height, args.res, even=video)
        estimated = check_path_disk(Path(out), video, args.frames or DEFAULT_FRAMES, w, h, len(outputs),
                                    args.fps or DEFAULT_FPS)
        print(estimated, flush=True)  # before the poses: a long path takes a while to sample
    cameras, fps = make_path(args.path, rig, args.frames, args.width, args.height, args.res, views,
                             args.camera_path, args.fps, even=video)
    check_frame_count(len(cameras), args.allow_many_frames)
    line = check_path_disk(Path(out), video, len(cameras), int(cameras.width[0]), int(cameras.height[0]),
                           len(outputs), fps)
    if line != estimated:
        print(line)
    near, far = path_bounds(rig, cameras)
    if comm.distributed:  # each worker renders its share of the frames; rank 0 writes them in order
        task = ShardedFrames(task, cameras, near, far, comm)
        if not comm.is_main:
            task.serve()
            return 0
    cams_file = saved_path_file(Path(out), video, args.camera_path if args.path == "file" else None)
    start = time.perf_counter()
    written = render_path(task, cameras, near, far, Path(out), outputs, fps, progress=not args.no_progress)
    seconds = time.perf_counter() - start
    save_camera_path(cams_file, cameras, rig, fps)
    for name, path in written.items():
        print(f"{name}: {path}")
    print(f"camera path: {cams_file} (re-render with --path file --camera-path {cams_file})")
    print(f"{len(cameras)} frames in {seconds:.1f} s ({seconds / len(cameras):.2f} s/frame)")
    return 0


def check_frame_count(frames: int, allowed: bool) -> None:
    """Refuse a path of more than MAX_PATH_FRAMES frames unless --allow-many-frames says it is meant."""
    from ngpkit.cameras.paths import DEFAULT_FPS

    if frames > MAX_PATH_FRAMES and not allowed:
        raise NgpError(f"a camera path of {frames:,} frames ({frames / DEFAULT_FPS / 3600:,.1f} hours of video at "
                       f"{DEFAULT_FPS:g} fps) is more than {MAX_PATH_FRAMES:,}; lower --frames, or pass "
                       "--allow-many-frames if that is meant")


def check_path_disk(out: Path, video: bool, frames: int, width: int, height: int, outputs: int, fps: float,
                    free: int | None = None) -> str:
    """The line announcing a path render with its disk estimate; NgpError when the estimate
    exceeds the disk free where it is written (`free`: default what is free now)."""
    from ngpkit.memory import format_bytes

    estimate = frames * width * height * outputs * FRAME_BYTES_PER_PIXEL["mp4" if video else "png"]
    if free is None:
        folder = out.absolute().parent
        while not folder.exists():
            folder = folder.parent
        free = shutil.disk_usage(folder).free
    seconds = frames / fps
    what = f"{frames:,} frames of {width}x{height} ({seconds / 60:,.1f} min at {fps:g} fps)"
    if estimate > free:
        raise NgpError(f"{out}: {what} would take about {format_bytes(estimate)} on disk, {format_bytes(free)} is "
                       "free; lower --frames or the frame size, or write elsewhere (--out)")
    return f"rendering {what} to {out}: about {format_bytes(estimate)} on disk"


class ShardedFrames:
    """A task stand-in for `render_path` on data-parallel workers: frame k is rendered by worker
    k % world and gathered on rank 0, which asks for the frames in order."""

    def __init__(self, task, cameras, near, far, comm):
        self._frames = comm.sharded_map(
            lambda k: task.render_camera(cameras, k, float(near[k]), float(far[k])), range(len(cameras)),
            "gathering frames")

    def render_camera(self, cameras, index: int, near: float, far: float) -> dict:
        k, frame = next(self._frames)
        assert k == index, (k, index)  # render_path renders the path's frames in order
        return frame

    def serve(self) -> None:
        """Workers other than rank 0: render this worker's frames until the path is done."""
        for _ in self._frames:
            pass


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def saved_path_file(out: Path, video: bool, camera_path: Path | None) -> Path:
    """Where the rendered path is saved: OUT.cameras.json beside an MP4, DIR/cameras.json beside
    PNG frames; never the input path file itself (`--path file --camera-path F.cameras.json --out
    F.mp4`): then OUT.sampled.cameras.json (DIR/cameras.sampled.json), so the user's hand-written
    keyframes are kept."""
    target = out.with_suffix(".cameras.json") if video else out / "cameras.json"
    while camera_path is not None and _same_file(target, Path(camera_path)):
        name = target.name
        base, ending = (name[: -len(".cameras.json")], ".cameras.json") if name.endswith(".cameras.json") else \
            (name[: -len(".json")], ".json")
        target = target.with_name(f"{base}.sampled{ending}")
    return target
