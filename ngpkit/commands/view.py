"""`ngp view RUN`: a live viewer in the browser (drag to orbit) for a trained run."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import DEVICE_HELP, default_device
from ngpkit.errors import NgpError


def add_server_args(p: argparse.ArgumentParser, with_flag: bool = False) -> None:
    """--port / --host (and --view for `ngp train`)."""
    if with_flag:
        p.add_argument("--view", action="store_true", help="serve a live viewer of the model while it trains")
    p.add_argument("--port", type=int, default=8000, help="viewer port (default 8000; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="viewer address (default 127.0.0.1: this machine only)")


def register(subparsers) -> None:
    p = subparsers.add_parser("view", help="live viewer of a trained run in the browser",
                              description="Serve a page that renders the run from a camera you drag (orbit), "
                                          "coarse while moving and refined when still.")
    p.add_argument("run", type=Path, help="run directory")
    p.add_argument("--data", type=Path, help="another copy of the same scene")
    p.add_argument("--device", default=default_device(), help=DEVICE_HELP)
    add_server_args(p)
    p.set_defaults(func=run)


def start_viewer(task, scene, host: str, port: int, lock=None, title: str = "", method: str = ""):
    """Build the viewer for `task` and serve it from a daemon thread; returns the server."""
    from ngpkit.viewer.server import ViewerState, make_server, start_in_thread, url_of

    state = ViewerState(task, scene.rig(), lock=lock, title=title, method=method)
    try:
        server = make_server(state, host, port)
    except OSError as exc:
        raise NgpError(f"viewer: cannot listen on {host}:{port} ({exc.strerror or exc})") from exc
    start_in_thread(server)
    print(f"viewer: {url_of(server)}")
    return server


def wait_until_interrupted(server) -> None:
    import time

    print("viewer running; press Ctrl-C to stop")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        server.shutdown()
        server.server_close()


def run(args: argparse.Namespace) -> int:
    from ngpkit.commands.common import open_radiance_run
    from ngpkit.runs import read_run

    task, scene = open_radiance_run(args.run, args.data, args.device, "view")
    server = start_viewer(task, scene, args.host, args.port, title=Path(args.run).resolve().name,
                          method=read_run(args.run).method.name)
    wait_until_interrupted(server)
    return 0
