"""`Viewer`: the live viewer of a radiance run on viser (the library nerfstudio's viewer uses).

The 3D view is the method's frame: the training cameras as frustums with thumbnails, the scene box,
the sparse points of `ngp process` scenes, and behind them the model rendered from the browser's
camera (worker.py). The panel has the render controls, the training stats with pause / resume
(`ngp train --view`), and the keyframe camera-path editor. The server binds 127.0.0.1 unless told
otherwise and applies guard.py's limits.
"""

from __future__ import annotations

import contextlib
import io
import ipaddress
import logging
import math
import socket
import sys
import threading
import warnings
from pathlib import Path

from ngpkit.cameras import CameraRig
from ngpkit.errors import NgpError
from ngpkit.viewer.controls import TrainingPanel, add_render_controls, notify
from ngpkit.viewer.editor import PathEditor, client_view
from ngpkit.viewer.guard import Guard, Limits, OneLine, loop_exception_handler
from ngpkit.viewer.scene_objects import (
    add_scene_box,
    add_sparse_points,
    add_training_cameras,
    frustum_scale,
    set_thumbnails,
    train_images,
)
from ngpkit.viewer.worker import RenderWorker

log = logging.getLogger("ngpkit.viewer")
# Server-side message handlers the viewer does not use: a share URL would open a public tunnel to
# this machine, and file uploads would buffer whatever a client sends.
UNUSED_HANDLERS = ("ShareUrlRequest", "ShareUrlDisconnect", "FileTransferStartUpload", "FileTransferPart")


def check_listen(host: str, port: int) -> None:
    """NgpError unless this machine can listen on host:port (viser would otherwise retry forever
    on an address it cannot bind, or move to another port silently)."""
    if not 0 <= port <= 65535:
        raise NgpError(f"viewer: port {port} is not in 0..65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise NgpError(f"viewer: cannot resolve --host {host} ({exc})") from exc
    family, kind, proto, _, address = infos[0]
    try:
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will (TIME_WAIT is fine)
            probe.bind(address)
    except OSError as exc:
        raise NgpError(f"viewer: cannot listen on {host}:{port} ({exc.strerror or exc})") from exc


WILDCARDS = ("", "0.0.0.0", "::")


def _is_loopback(host: str) -> bool:
    """Whether `host` (a name or an address) is this machine's loopback only."""
    name = host.strip("[]").lower()
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        infos = socket.getaddrinfo(name, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def machine_addresses() -> list[str]:
    """This machine's addresses other machines may reach it at (not loopback): the one its default
    route leaves from first (found without sending anything), then those its host name resolves
    to; its host name when it has none of either."""
    found: list[str] = []
    for family, target in ((socket.AF_INET, "192.0.2.1"), (socket.AF_INET6, "2001:db8::1")):  # documentation-only addresses
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.connect((target, 9))  # a UDP "connect" only picks the route and the source address
                found.append(probe.getsockname()[0])
        except OSError:
            continue
    try:
        found += [info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None, type=socket.SOCK_STREAM)]
    except (socket.gaierror, UnicodeError):
        pass
    addresses = [a for a in dict.fromkeys(a.split("%")[0] for a in found) if not ipaddress.ip_address(a).is_loopback]
    return addresses or [socket.gethostname()]


def exposure(host: str) -> str | None:
    """The warning for a viewer bound beyond this machine's loopback (None when it is not)."""
    if host.strip("[]") in WILDCARDS:
        return (f"the viewer listens on every network interface (--host {host or '0.0.0.0'}): anyone who can reach "
                "this machine can see and steer the model and save camera paths into the run; --host 127.0.0.1 "
                "keeps it on this machine")
    if not _is_loopback(host):
        return (f"the viewer listens on {host}, beyond this machine: anyone who can reach that address can see and "
                "steer the model and save camera paths into the run; --host 127.0.0.1 keeps it on this machine")
    return None


def _log_to_stderr() -> None:
    """Viewer messages as 'viewer: ...' lines on stderr (once per process), rate limited."""
    if any(getattr(h, "_ngp_viewer", False) for h in log.handlers):
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("viewer: %(message)s"))
    handler.addFilter(OneLine())
    handler._ngp_viewer = True
    log.addHandler(handler)
    log.setLevel(logging.INFO)


class Viewer:
    """Serve a viewer of `task` (a radiance task) with `scene`'s cameras; `trainer` while training.

    `lock` is the Trainer's step lock (renders take it band by band); `run_dir` is where camera
    paths are saved (RUN/camera_paths/); `thumbnails()`, for a scene without images, reads the
    training images (in a background thread) for the frustums' thumbnails."""

    def __init__(self, task, scene, run_dir: Path, host: str = "127.0.0.1", port: int = 8000, lock=None,
                 trainer=None, title: str = "", method: str = "", limits: Limits | None = None, thumbnails=None):
        self.task, self.scene, self.run_dir = task, scene, Path(run_dir)
        self.rig: CameraRig = scene.rig()
        self.host, self.port, self.lock, self.trainer = host, port, lock, trainer
        self.title, self.method, self.limits = title, method, limits or Limits()
        self.server = None
        self.worker: RenderWorker | None = None
        self.training: TrainingPanel | None = None
        self.editor: PathEditor | None = None
        self.guard: Guard | None = None
        self.thumbnails = thumbnails
        self.frustums: list = []  # (training position, frustum handle)
        self.box = self.points = None  # the scene box and sparse points handles (None: not shown)
        self.thumbnails_done = threading.Event()

    @property
    def urls(self) -> list[str]:
        """The addresses to open: the bound one, or bound to every interface, this machine's
        network addresses (`machine_addresses`: where other machines reach it), never localhost."""
        hosts = machine_addresses() if self.host.strip("[]") in WILDCARDS else [self.host.strip("[]")]
        port = self.server.get_port()
        return [f"http://{h if ':' not in h else f'[{h}]'}:{port}/" for h in hosts]

    @property
    def url(self) -> str:
        return self.urls[0]

    def start(self) -> Viewer:
        import viser

        _log_to_stderr()
        check_listen(self.host, self.port)
        self.guard = Guard(self.host, self.limits)
        with self.guard.hardened_serve(), contextlib.redirect_stdout(io.StringIO()):  # viser's banner
            server = viser.ViserServer(host=self.host, port=self.port, label=self.title or "ngp viewer",
                                       verbose=False)
        self.server = server
        if not self.guard.applied:
            self.stop()
            raise NgpError("viewer: the server's request checks could not be installed (viser is not the pinned "
                           "version 1.1.1?); refusing to serve without them")
        loop = server.get_event_loop()
        loop.call_soon_threadsafe(loop.set_exception_handler, loop_exception_handler)
        # viser warns (two lines on stderr) about a crafted value before handing it on; camera.py and
        # controls.py refuse such values with a message of their own
        warnings.filterwarnings("ignore", category=UserWarning, module=r"viser\.infra\._messages")
        self._drop_unused_handlers()
        server.gui.configure_theme(show_share_button=False, control_width="medium")
        self._build_scene()
        self.worker = RenderWorker(self.task, self.rig, self.lock,
                                   model_step=(lambda: self.trainer.step) if self.trainer is not None else (lambda: 0))
        self._build_panel()
        self.worker.start()
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)
        return self

    def _drop_unused_handlers(self) -> None:
        from viser import _messages

        handlers = self.server._websock_server._incoming_handlers
        for name in UNUSED_HANDLERS:
            handlers.pop(getattr(_messages, name), None)

    def _build_scene(self) -> None:
        server, rig = self.server, self.rig
        up = rig.up()
        server.scene.set_up_direction(tuple(float(v) for v in up))
        first = rig.c2w()[0, :3, 3]  # start at (around the scene: behind) the first training camera
        start = first if rig.forward_facing else rig.center + 1.25 * (first - rig.center)
        server.initial_camera.position = tuple(float(v) for v in start)
        server.initial_camera.look_at = tuple(float(v) for v in rig.center)
        server.initial_camera.up = tuple(float(v) for v in up)
        server.initial_camera.fov = math.radians(rig.reference_fov_y())
        server.scene.world_axes.visible = False
        images = train_images(self.scene)
        self.frustums = add_training_cameras(server, rig, images, self.scene.background, on_click=self._go_to)
        if images is None and self.thumbnails is not None:
            threading.Thread(target=self._load_thumbnails, name="ngp-viewer-thumbnails", daemon=True).start()
        else:
            self.thumbnails_done.set()
        self.box = add_scene_box(server, self.scene.aabb)
        self.points = add_sparse_points(server, self.scene, point_size=0.1 * frustum_scale(rig))

    def show_overlays(self, visible: bool) -> None:
        """Show or hide what is drawn over the render: training frustums, scene box, sparse points."""
        for handle in [*(h for _, h in self.frustums or []), self.box, self.points]:
            if handle is not None:
                handle.visible = visible

    def _load_thumbnails(self) -> None:
        try:
            images = self.thumbnails()
            if images is not None:
                set_thumbnails(self.frustums, images, self.scene.background)
        except Exception as exc:  # thumbnails are a nicety; never a traceback
            log.info("frustums without thumbnails: %s", exc)
        finally:
            self.thumbnails_done.set()

    def _build_panel(self) -> None:
        server = self.server
        what = " · ".join(p for p in (self.title, self.method) if p)
        server.gui.add_markdown(f"**{what}**  \ndrag to orbit · click a camera to look through it" if what else
                                "drag to orbit · click a camera to look through it")
        add_render_controls(server, self.worker)
        overlays = server.gui.add_checkbox("Show cameras and box", initial_value=True,
                                           hint="training cameras, the scene box and sparse points")
        overlays.on_update(lambda _: self.show_overlays(overlays.value))
        if self.trainer is not None:
            self.training = TrainingPanel(server, self.trainer, self.run_dir, self.worker)
        self.editor = PathEditor(server, self.rig, self.run_dir, frustum_scale(self.rig))

    # --- clients -----------------------------------------------------------------------------
    async def _connected(self, client) -> None:
        """Runs on the event loop before the client's first camera message is handed on, so the
        camera callback below sees that message too."""
        self.worker.add_client(client.client_id, client)

        async def moved(camera) -> None:
            self.worker.camera_moved(client.client_id, camera.wxyz, camera.position, camera.fov, camera.image_width,
                                     camera.image_height)

        client.camera.on_update(moved)

    async def _disconnected(self, client) -> None:
        self.worker.remove_client(client.client_id)

    def _go_to(self, event, c2w, fov_deg: float) -> None:
        """A training frustum was clicked: look through that camera."""
        from ngpkit.viewer.camera import viser_pose

        client = event.client
        try:
            client_view(client)  # the client's camera must be known before it is moved
            wxyz, position = viser_pose(c2w)
            with client.atomic():
                client.camera.fov = math.radians(fov_deg)
                client.camera.position = position
                client.camera.wxyz = wxyz
        except Exception as exc:
            log.warning("could not move a client's camera: %s", exc)
            notify(client, f"could not move the camera: {exc}")

    # --- life ---------------------------------------------------------------------------------
    def training_done(self, how: str) -> None:
        """Training returned (`how`: finished / interrupted); the viewer keeps serving the model."""
        if self.training is not None:
            self.training.done(how)

    def stop(self) -> None:
        if self.training is not None:
            self.training.close()
        if self.worker is not None:
            self.worker.stop()
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
