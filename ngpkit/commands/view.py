"""`ngp view RUN`: the live viewer (viser) of a trained run in the browser; `ngp train --view` starts
the same viewer on the model while it trains."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import DEVICE_HELP, add_render_settings, default_device


def add_server_args(p: argparse.ArgumentParser, with_flag: bool = False) -> None:
    """--port / --host (and --view for `ngp train`)."""
    if with_flag:
        p.add_argument("--view", action="store_true", help="serve a live viewer of the model while it trains")
    p.add_argument("--port", type=int, default=8000, help="viewer port (default 8000; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="viewer address (default 127.0.0.1: this machine only)")


def register(subparsers) -> None:
    p = subparsers.add_parser("view", help="live viewer of a trained run in the browser",
                              description="Serve a 3D viewer (viser) of the run: the training cameras, the scene "
                                          "box and sparse points, the model rendered from the camera you drag "
                                          "(rgb, depth or opacity), and a keyframe editor that saves camera paths "
                                          "for `ngp render RUN --path file`.")
    p.add_argument("run", type=Path, help="run directory")
    p.add_argument("--data", type=Path, help="another copy of the same scene")
    p.add_argument("--device", default=default_device(), help=DEVICE_HELP)
    add_server_args(p)
    add_render_settings(p)
    p.set_defaults(func=run)


def start_viewer(task, scene, host: str, port: int, run_dir: Path, lock=None, trainer=None, title: str = "",
                 method: str = "", thumbnails=None):
    """Start the viewer of `task` (with `trainer`'s stats and pause button while training) and
    print its address (with a warning when it is served beyond this machine); returns the Viewer."""
    import sys

    from ngpkit.viewer.app import Viewer, exposure

    viewer = Viewer(task, scene, run_dir, host, port, lock=lock, trainer=trainer, title=title, method=method,
                    thumbnails=thumbnails).start()
    warning = exposure(host)
    if warning is not None:
        print(f"warning: {warning}", file=sys.stderr, flush=True)
    urls = viewer.urls
    print(f"viewer: {urls[0]}" + (f" (also {', '.join(urls[1:])})" if len(urls) > 1 else ""), flush=True)
    return viewer


def wait_until_interrupted(viewer, training: str | None = None) -> None:
    """Serve until Ctrl-C; `training` ("finished" / "interrupted") is shown in the panel. Sleeps
    in slices (`WAIT_SLICE_S`): a Ctrl-C that the kernel delivered to one of the server's threads
    does not wake a sleeping main thread, which sees it at the end of its slice."""
    import time

    from ngpkit.viewer.lock import WAIT_SLICE_S

    if training is not None:
        viewer.training_done(training)
    print("viewer running; press Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(WAIT_SLICE_S)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()


def run(args: argparse.Namespace) -> int:
    from ngpkit.commands.common import open_radiance_run, render_settings
    from ngpkit.runs import read_run
    from ngpkit.viewer.thumbnails import dataset_train_images

    task, scene = open_radiance_run(args.run, args.data, args.device, "view", render_settings(args))  # cameras only, unless --data
    viewer = start_viewer(task, scene, args.host, args.port, Path(args.run), title=Path(args.run).resolve().name,
                          method=read_run(args.run).method.name,
                          thumbnails=lambda: dataset_train_images(Path(args.run), args.data, scene))
    wait_until_interrupted(viewer)
    return 0
