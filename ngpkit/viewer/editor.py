"""The keyframe camera-path editor: add the current view as a keyframe, preview the path, save it
as the camera-path JSON `ngp render RUN --path file --camera-path FILE` renders (see keyframes.py).

Keyframes are drawn as orange frustums and the path as the line `ngp render` will follow (the
same splines). The preview slider moves the camera of the client that drags it along the path.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np

from ngpkit.cameras import CameraRig
from ngpkit.cameras.paths import DEFAULT_FPS
from ngpkit.viewer.camera import view_from_client, viser_pose
from ngpkit.viewer.controls import as_number, guarded, notify
from ngpkit.viewer.keyframes import MAX_FPS, MAX_OUTPUT_SIDE, KeyframePath, save_path

SAMPLES_PER_SECOND = 15  # of the drawn path line
KEY_COLOR = (240, 140, 20)


def client_view(client):
    """The validated view of a client's current camera (ViewError when it has sent a bad one)."""
    cam = client.camera
    return view_from_client(cam.wxyz, cam.position, cam.fov, cam.image_width, cam.image_height)


class PathEditor:
    """The "Camera path" folder of the panel; saves into RUN/camera_paths/."""

    def __init__(self, server, rig: CameraRig, run_dir: Path, frustum_scale: float):
        self.server, self.rig, self.run_dir, self.scale = server, rig, Path(run_dir), frustum_scale
        self.path = KeyframePath()
        self._lock = threading.Lock()
        self._drawn: list = []
        gui = server.gui
        width, height = rig.reference_size()
        with gui.add_folder("Camera path"):
            self.summary = gui.add_markdown(self._summary())
            add = gui.add_button("Add keyframe", hint="the current view becomes the next keyframe")
            remove = gui.add_button("Remove last keyframe")
            clear = gui.add_button("Clear keyframes")
            self.seconds = gui.add_number("Seconds per keyframe", 2.0, min=0.1, max=60.0, step=0.1)
            self.preview = gui.add_slider("Preview", min=0.0, max=1.0, step=0.01, initial_value=0.0,
                                          hint="move the camera along the path")
            self.fps = gui.add_number("FPS", DEFAULT_FPS, min=1, max=MAX_FPS, step=1)
            self.width = gui.add_number("Width", width, min=16, max=MAX_OUTPUT_SIDE, step=1)
            self.height = gui.add_number("Height", height, min=16, max=MAX_OUTPUT_SIDE, step=1)
            self.name = gui.add_text("File name", "path", hint="saved as RUN/camera_paths/NAME.json")
            save = gui.add_button("Save camera path")
        add.on_click(guarded(self.add_keyframe))
        remove.on_click(guarded(self.remove_keyframe))
        clear.on_click(guarded(self.clear))
        self.seconds.on_update(guarded(self.set_seconds))
        self.preview.on_update(guarded(self.preview_at))
        save.on_click(guarded(self.save))

    # --- callbacks (each gets a viser GuiEvent; errors become notifications via `guarded`) ----
    def add_keyframe(self, event) -> None:
        view = client_view(event.client)
        with self._lock:
            self.path.add(view.c2w, view.fov_y_deg)
        self.redraw()

    def remove_keyframe(self, event) -> None:
        with self._lock:
            if self.path.keyframes:
                self.path.keyframes.pop()
        self.redraw()

    def clear(self, event) -> None:
        with self._lock:
            self.path.keyframes.clear()
        self.redraw()

    def set_seconds(self, event) -> None:
        seconds = as_number(self.seconds.value, 0.1, 60.0, "seconds per keyframe")
        with self._lock:
            self.path.seconds = seconds
        self.redraw()

    def preview_at(self, event) -> None:
        fraction = as_number(self.preview.value, 0.0, 1.0, "preview")
        with self._lock:
            if not self.path.keyframes or event.client is None:
                return
            c2w, fov = self.path.pose_at(fraction * self.path.duration())
        wxyz, position = viser_pose(c2w)
        cam = event.client.camera
        with event.client.atomic():
            cam.fov = math.radians(fov)
            cam.position = position
            cam.wxyz = wxyz

    def save(self, event) -> Path:
        fps = as_number(self.fps.value, 1, MAX_FPS, "fps")
        width = as_number(self.width.value, 16, MAX_OUTPUT_SIDE, "width", whole=True)
        height = as_number(self.height.value, 16, MAX_OUTPUT_SIDE, "height", whole=True)
        with self._lock:
            try:
                target = save_path(self.run_dir, self.name.value, self.path, self.rig, fps, width, height)
            except OSError as exc:  # making the folder (a failed write itself is an NgpError naming the file)
                raise ValueError(f"{exc.filename or self.run_dir}: cannot write: {exc.strerror or exc}") from exc
        run = self.run_dir
        notify(event.client, f"saved {target}; render it with: ngp render {run} --path file --camera-path {target}",
               error=False)
        return target

    # --- drawing ---------------------------------------------------------------------------
    def _summary(self) -> str:
        n = len(self.path.keyframes)
        return f"{n} keyframe{'s' if n != 1 else ''}, {self.path.duration():.1f} s"

    def redraw(self) -> None:
        """Keyframe frustums and the path line in the 3D view, and the summary text."""
        with self._lock:
            keys = list(self.path.keyframes)
            line = None
            if len(keys) > 1:
                t = np.linspace(0.0, self.path.duration(), max(2, int(self.path.duration() * SAMPLES_PER_SECOND) + 1))
                pos = self.path.sample(t)[0][:, :3, 3]
                line = np.stack([pos[:-1], pos[1:]], axis=1).astype(np.float32)
            summary = self._summary()
        for handle in self._drawn:
            handle.remove()
        self._drawn = []
        w, h = self.rig.reference_size()
        for k, key in enumerate(keys):
            wxyz, position = viser_pose(key.c2w)
            self._drawn.append(self.server.scene.add_camera_frustum(
                f"/camera_path/key_{k}", fov=math.radians(key.fov_y_deg), aspect=w / h, scale=self.scale,
                thickness=2.0, thickness_units="screen", color=KEY_COLOR, wxyz=wxyz, position=position))
        if line is not None:
            self._drawn.append(self.server.scene.add_line_segments("/camera_path/line", line, KEY_COLOR,
                                                                   thickness=2.0, thickness_units="screen"))
        self.summary.content = summary
