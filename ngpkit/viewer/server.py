"""A small live viewer: one static page plus a JPEG render endpoint, on python's http.server.

No extra dependency: the page is plain HTML + a few lines of JS (orbit controls; it asks for
a low-resolution frame while the camera moves and a full one when it stops), and each frame is
one HTTP GET, so the standard library's threading HTTP server is enough. Binds to 127.0.0.1
unless told otherwise.

Endpoints:
  GET /               the viewer page
  GET /api/info       JSON: orbit basis (center, up, e1, e2), start azimuth/elevation/radius,
                      vertical field of view, full frame size, method, run name
  GET /api/render     image/jpeg of the camera at azimuth `az`, elevation `el` (degrees) and
                      distance `r` from the centre (or `c2w` = 16 comma-separated numbers,
                      row-major, in the method's frame); `w`, `h` frame size; `output` rgb |
                      depth | opacity; the X-Render-Ms header gives the render time.

Renders run one at a time under a lock; while training (`ngp train --view`) that lock is the
Trainer's step lock, so a frame is rendered between two optimizer steps. `FairLock` hands the
lock out in request order, so the training loop cannot starve the viewer.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlparse

import numpy as np

from ngpkit.cameras import CameraRig
from ngpkit.cameras.paths import path_bounds, pinhole_cameras

MAX_SIDE = 2048  # largest frame side the endpoint renders


class FairLock:
    """A ticket lock: waiters acquire in arrival order (threading.Lock promises no order, and a
    thread that releases and re-acquires in a loop can keep it for ever)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._next = 0
        self._serving = 0

    def acquire(self) -> None:
        with self._cond:
            ticket = self._next
            self._next += 1
            while ticket != self._serving:
                self._cond.wait()

    def release(self) -> None:
        with self._cond:
            self._serving += 1
            self._cond.notify_all()

    @property
    def waiting(self) -> int:
        """Threads queued behind the holder."""
        with self._cond:
            return max(self._next - self._serving - 1, 0)

    def __enter__(self) -> FairLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class BadRequest(ValueError):
    pass


class ViewerState:
    """What the endpoint needs: the task, the training-camera rig (method frame) and its orbit."""

    def __init__(self, task, rig: CameraRig, lock=None, title: str = "", method: str = ""):
        self.task, self.rig = task, rig
        self.lock = lock if lock is not None else FairLock()
        self.title, self.method = title, method
        self.basis = rig.orbit()
        _, self.elevation, self.radius = self.basis.spherical(rig.c2w()[0, :3, 3])
        self.width, self.height = rig.reference_size()
        self.fov_y = rig.reference_fov_y()
        self.frames = 0

    def info(self) -> dict:
        b = self.basis
        return {"title": self.title, "method": self.method, "center": b.center.tolist(), "up": b.up.tolist(),
                "e1": b.e1.tolist(), "e2": b.e2.tolist(), "azimuth": 0.0, "elevation": self.elevation,
                "radius": self.radius, "fov_y_deg": self.fov_y, "width": self.width, "height": self.height}

    def orbit_c2w(self, az_deg: float, el_deg: float, radius: float) -> np.ndarray:
        return self.basis.pose(az_deg, el_deg, radius)

    def render(self, c2w: np.ndarray, width: int, height: int, output: str = "rgb") -> np.ndarray:
        """Float RGB (H, W, 3) of one camera; the vertical field of view is the training cameras'."""
        from ngpkit.imsave import DepthColors, frame_images

        fy = 0.5 * height / math.tan(math.radians(self.fov_y) / 2.0)
        cams = pinhole_cameras(c2w[None], width, height, fy, fy)
        near, far = path_bounds(self.rig, cams)
        with self.lock:
            out = self.task.render_camera(cams, 0, float(near[0]), float(far[0]))
        self.frames += 1
        return frame_images(out, [output], DepthColors())[output]


def _float(query: dict, key: str, default: float | None = None) -> float:
    if key not in query:
        if default is None:
            raise BadRequest(f"missing parameter '{key}'")
        return default
    try:
        value = float(query[key][0])
    except ValueError:
        raise BadRequest(f"parameter '{key}' must be a number") from None
    if not math.isfinite(value):
        raise BadRequest(f"parameter '{key}' must be finite")
    return value


def parse_render_query(state: ViewerState, query: dict) -> tuple[np.ndarray, int, int, str]:
    """(c2w, width, height, output) from the query string of /api/render."""
    width = int(_float(query, "w", state.width))
    height = int(_float(query, "h", state.height))
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise BadRequest(f"w and h must lie in 1..{MAX_SIDE}")
    output = query.get("output", ["rgb"])[0]
    if output not in ("rgb", "depth", "opacity"):
        raise BadRequest("output must be rgb, depth or opacity")
    if "c2w" in query:
        try:
            values = [float(v) for v in query["c2w"][0].split(",")]
        except ValueError:
            raise BadRequest("c2w must be 16 comma-separated numbers") from None
        if len(values) != 16 or not all(math.isfinite(v) for v in values):
            raise BadRequest("c2w must be 16 comma-separated finite numbers")
        c2w = np.asarray(values).reshape(4, 4)
    else:
        radius = _float(query, "r", state.radius)
        if radius <= 0:
            raise BadRequest("r must be positive")
        c2w = state.orbit_c2w(_float(query, "az", 0.0), _float(query, "el", state.elevation), radius)
    return c2w, width, height, output


def _page() -> bytes:
    return resources.files("ngpkit.viewer").joinpath("static/index.html").read_bytes()


def make_handler(state: ViewerState) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "ngpkit-viewer"

        def log_message(self, format: str, *args) -> None:  # keep the terminal (and progress bars) quiet
            return

        def _send(self, status: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            url = urlparse(self.path)
            try:
                if url.path in ("/", "/index.html"):
                    self._send(HTTPStatus.OK, _page(), "text/html; charset=utf-8")
                elif url.path == "/api/info":
                    self._send(HTTPStatus.OK, json.dumps(state.info()).encode(), "application/json")
                elif url.path == "/api/render":
                    c2w, w, h, output = parse_render_query(state, parse_qs(url.query))
                    t0 = time.perf_counter()
                    img = state.render(c2w, w, h, output)
                    ms = (time.perf_counter() - t0) * 1000.0
                    self._send(HTTPStatus.OK, encode_jpeg(img), "image/jpeg", {"X-Render-Ms": f"{ms:.1f}"})
                else:
                    self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")
            except BadRequest as exc:
                self._send(HTTPStatus.BAD_REQUEST, str(exc).encode(), "text/plain")
            except (BrokenPipeError, ConnectionResetError):
                return  # the page went away mid-answer

    return Handler


def encode_jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image

    from ngpkit.imsave import to_uint8

    buf = io.BytesIO()
    Image.fromarray(to_uint8(img)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def make_server(state: ViewerState, host: str = "127.0.0.1", port: int = 8000) -> ThreadingHTTPServer:
    """A threading HTTP server for `state` (port 0 picks a free port: see server.server_address)."""
    server = ThreadingHTTPServer((host, port), make_handler(state))
    server.daemon_threads = True
    return server


def start_in_thread(server: ThreadingHTTPServer) -> threading.Thread:
    thread = threading.Thread(target=server.serve_forever, name="ngp-viewer", daemon=True)
    thread.start()
    return thread


def url_of(server: ThreadingHTTPServer) -> str:
    host, port = server.server_address[:2]
    return f"http://{host}:{port}/"
