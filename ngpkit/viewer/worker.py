"""The render thread: one thread renders every client's latest camera and sends it as the page's
background image.

Per client it keeps the latest validated camera. A moved camera gets a preview frame at once
(`preview_scale` of the resolution; previews always finish, so something shows while dragging);
once the camera has been still for `settle` seconds it gets a full frame, which is abandoned
between bands if the camera moves again or the client leaves. While training, a still camera is
re-rendered every `refresh` seconds when the model has taken steps since its last frame. One
thread renders, whatever the number of clients, so a render costs at most one core's share. Those
seconds are read from an injectable clock (`time.monotonic` by default; tests move a fake one), and
`wait_idle` returns once the thread has found nothing left to render.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from ngpkit.cameras import CameraRig
from ngpkit.viewer.camera import MIN_SIDE, View, ViewError, view_from_client
from ngpkit.viewer.render import BAND_RAYS, OUTPUTS, Frame, render_view

log = logging.getLogger("ngpkit.viewer")


@dataclass
class Settings:
    """What every client's frames look like (the viewer's Render controls)."""

    output: str = "rgb"
    max_side: int = 384  # longer side of a full frame (CPU renders are slow: raise it in the panel)
    preview_scale: float = 0.25  # preview frames while the camera moves, as a fraction of max_side

    def check(self) -> None:
        if self.output not in OUTPUTS:
            raise ViewError(f"output must be one of {', '.join(OUTPUTS)}")
        if not 0.05 <= float(self.preview_scale) <= 1.0:
            raise ViewError("preview scale must lie between 0.05 and 1")


@dataclass
class _Client:
    handle: object  # viser ClientHandle (anything with scene.set_background_image and add_notification)
    view: View | None = None
    version: int = 0  # bumped by every camera or settings change
    moved_at: float = 0.0
    shown: tuple | None = None  # (version, full, model step, time) of the frame on screen
    frames: list[Frame] = field(default_factory=list)  # the last few frames sent (newest last)
    error: str | None = None  # the last error told to this client (told once)
    gone: bool = False


class RenderWorker:
    """Renders for every registered client from a single daemon thread (`start`, `stop`)."""

    def __init__(self, task, rig: CameraRig, lock=None, model_step: Callable[[], int] = lambda: 0,
                 settle: float = 0.25, refresh: float = 1.0, jpeg_quality: int = 85, band_rays: int = BAND_RAYS,
                 clock: Callable[[], float] = time.monotonic):
        self.task, self.rig, self.lock, self.band_rays = task, rig, lock, band_rays
        self.model_step, self.clock = model_step, clock
        self.settle, self.refresh, self.jpeg_quality = settle, refresh, jpeg_quality
        self.settings = Settings()
        self._clients: dict[int, _Client] = {}
        self._cond = threading.Condition()
        self._stopped = False
        self._idle_looks = 0  # times the thread looked for a frame to render and found none
        self._thread: threading.Thread | None = None
        self.frames_sent = 0
        self.frames_abandoned = 0
        self.last_frame: Frame | None = None
        self.sent: deque[tuple[int, int, int, bool]] = deque(maxlen=256)  # (client, width, height, full) per frame

    # --- what the viser callbacks call ------------------------------------------------------
    def add_client(self, client_id: int, handle) -> None:
        with self._cond:
            self._clients[client_id] = _Client(handle)

    def remove_client(self, client_id: int) -> None:
        with self._cond:
            client = self._clients.pop(client_id, None)
            if client is not None:
                client.gone = True  # abandons its frame in flight

    def camera_moved(self, client_id: int, wxyz, position, fov, width, height) -> None:
        """A client's camera message; a bad one is refused with a message to that client."""
        try:
            view = view_from_client(wxyz, position, fov, width, height)
        except ViewError as exc:
            self._tell(client_id, str(exc))
            return
        self.set_view(client_id, view)

    def set_view(self, client_id: int, view: View) -> None:
        with self._cond:
            client = self._clients.get(client_id)
            if client is None:
                return
            client.view, client.version, client.moved_at = view, client.version + 1, self.clock()
            client.error = None
            self._cond.notify_all()

    def update_settings(self, **changes) -> None:
        """Change the shared render settings (ViewError for a bad value); every client re-renders."""
        candidate = Settings(**{**self.settings.__dict__, **changes})
        candidate.check()
        with self._cond:
            self.settings = candidate
            for client in self._clients.values():
                client.version += 1
                client.moved_at = 0.0  # not a camera move: go straight to a full frame
            self._cond.notify_all()

    def wait_idle(self, timeout: float = 60.0) -> None:
        """Return once the render thread, looking again after this call, finds nothing to render:
        every frame due by now (the clock's now) has been sent or abandoned."""
        with self._cond:
            looks = self._idle_looks
            self._cond.notify_all()  # look again now
            if not self._cond.wait_for(lambda: self._idle_looks > looks or self._stopped, timeout):
                raise TimeoutError(f"the render thread was still busy after {timeout:g} s")

    def frames_of(self, client_id: int) -> list[Frame]:
        with self._cond:
            client = self._clients.get(client_id)
            return list(client.frames) if client else []

    # --- the thread -------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="ngp-viewer-render", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _run(self) -> None:
        while True:
            with self._cond:
                job = self._next_job()
                while job is None and not self._stopped:
                    self._idle_looks += 1
                    self._cond.notify_all()  # for wait_idle
                    self._cond.wait(timeout=0.05)
                    job = self._next_job()
                if self._stopped:
                    return
            self._render(*job)

    def _next_job(self) -> tuple | None:
        """(client id, client, version, view, settings, full) of the most overdue frame, or None.
        Called under the lock, so the view and settings are those of `version`."""
        now = self.clock()
        step = self.model_step()
        for client_id, client in self._clients.items():
            if client.view is None or (client.error is not None and client.shown and client.shown[0] == client.version):
                continue
            settled = now - client.moved_at >= self.settle
            shown = client.shown
            job = client_id, client, client.version, client.view, self.settings
            if shown is None or shown[0] != client.version:
                return *job, settled
            if not shown[1] and settled:
                return *job, True
            if shown[1] and shown[2] != step and now - shown[3] >= self.refresh:
                return *job, True
        return None

    def _render(self, client_id: int, client: _Client, version: int, view: View, settings: Settings,
                full: bool) -> None:
        step = self.model_step()
        width, height = view.size(settings.max_side)
        preview = view.size(max(MIN_SIDE, round(settings.max_side * settings.preview_scale)))
        if not full and preview[0] < width:
            width, height = preview
        full = full or (width, height) == view.size(settings.max_side)

        def abandoned() -> bool:  # previews finish; full frames give way to a newer camera
            return self._stopped or client.gone or (full and client.version != version)

        try:
            frame = render_view(self.task, self.rig, view, width, height, settings.output, self.lock, abandoned,
                                self.band_rays)
        except Exception as exc:  # a failed render is told, never raised into the thread
            with self._cond:
                client.shown = (version, True, step, self.clock())
            self._tell(client_id, f"render failed: {exc}")
            return
        if frame is None:
            self.frames_abandoned += 1
            return
        frame.full = full
        try:
            client.handle.scene.set_background_image(frame.image, format="jpeg", jpeg_quality=self.jpeg_quality)
        except Exception as exc:
            log.warning("could not send a frame to client %s: %s", client_id, exc)
            return
        with self._cond:
            client.shown = (version, full, step, self.clock())
            client.frames = (client.frames + [frame])[-4:]
            self.frames_sent += 1
            self.last_frame = frame
            self.sent.append((client_id, frame.image.shape[1], frame.image.shape[0], full))

    def _tell(self, client_id: int, message: str) -> None:
        """One log line and one notification per distinct error of a client."""
        with self._cond:
            client = self._clients.get(client_id)
            if client is None or client.error == message:
                return
            client.error = message
        log.warning("client %s: %s", client_id, message)
        try:
            client.handle.add_notification(title="ngp viewer", body=message, color="red", auto_close_seconds=8.0)
        except Exception as exc:
            log.warning("could not notify client %s: %s", client_id, exc)
