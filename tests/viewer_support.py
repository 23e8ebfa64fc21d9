"""Support for the viewer tests: stand-ins for a radiance task and its scene (fast, no training),
and a minimal viser client that speaks viser 1.1.1's websocket protocol (msgpack messages up;
zstd-compressed msgpack windows down), sends cameras and GUI events and collects the background
images (the rendered frames) the server sends. The client drives the real server without a browser,
and sends what no browser would (crafted values, garbage)."""

from __future__ import annotations

import io
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import viser
import zstandard
from PIL import Image
from polling import until
from websockets.sync.client import connect

from ngpkit.cameras import CameraRig, Cameras, Normalization
from ngpkit.cameras.poses import look_at


def make_rig(n: int = 6, norm: Normalization | None = None, center=(0.0, 0.0, 0.0), radius: float = 4.0) -> CameraRig:
    """`n` 48x32 cameras on a circle about `center` (z up), looking at it."""
    center = np.asarray(center, dtype=np.float64)
    poses = np.stack([look_at(center + radius * np.array([math.cos(a), math.sin(a), 0.3]), center,
                              np.array([0.0, 0.0, 1.0])) for a in np.linspace(0, 2 * math.pi, n, endpoint=False)])
    return CameraRig(cameras=Cameras.create(poses, 40.0, 40.0, 24.0, 16.0, 48, 32), near=np.full(n, 0.05 * radius),
                     far=np.full(n, 2.0 * radius), center=center, forward_facing=False,
                     normalization=norm or Normalization())


class StandInTask:
    """A radiance task stand-in: colour from the camera position; `fail` raises instead. `calls`
    lists the (width, height) of each call; `on_call(n)`, when set, runs during the n-th call
    (1-based): what happens while a frame is in flight, at a known band."""

    def __init__(self, fail: bool = False, on_call: Callable[[int], object] | None = None):
        self.fail, self.on_call, self.calls = fail, on_call, []

    def render_camera(self, cameras, index, near, far):
        if self.fail:
            raise RuntimeError("the field is on fire")
        h, w = int(cameras.height[index]), int(cameras.width[index])
        self.calls.append((w, h))
        if self.on_call is not None:
            self.on_call(len(self.calls))
        shade = (np.tanh(cameras.c2w[index, :3, 3].numpy()) + 1.0) / 2.0
        return {"rgb": np.broadcast_to(shade, (h, w, 3)).astype(np.float32), "depth": np.ones((h, w), np.float32),
                "opacity": np.ones((h, w), np.float32)}


@dataclass
class StandInScene:
    """What the viewer reads of a Scene."""

    camera_rig: CameraRig
    root: Path | None = None
    background: str = "white"
    images: list = field(default_factory=list)
    aabb: np.ndarray = field(default_factory=lambda: np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))

    @property
    def normalization(self) -> Normalization:
        return self.camera_rig.normalization

    def rig(self) -> CameraRig:
        return self.camera_rig

    def train_indices(self) -> np.ndarray:
        return np.arange(len(self.camera_rig))


def wait(condition, timeout: float = 30.0, what: str = "condition"):
    """`condition()` once it is true (state a server's threads change without telling the test)."""
    return until(condition, timeout, what)


def decode_window(raw: bytes) -> list[dict]:
    """The messages of one server->client websocket message (viser's hybrid wire format)."""
    inner_len = int.from_bytes(raw[:8], "little")
    compressed_len = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + compressed_len], max_output_size=inner_len)
    return list(msgspec.msgpack.decode(inner)["messages"])


class ViserClient:
    """One connection; `frames` holds the decoded background images (H, W, 3 uint8) as they arrive."""

    def __init__(self, url: str, origin: str | None = "same", **kwargs):
        ws_url = url.replace("http://", "ws://", 1)
        if origin == "same":
            origin = url.rstrip("/")
        self.ws = connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"], origin=origin, open_timeout=30,
                          max_size=None, **kwargs)
        self.frames: list[np.ndarray] = []
        self.messages: list[dict] = []
        self.closed = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                if not isinstance(raw, bytes):
                    continue
                for message in decode_window(raw):
                    self.messages.append(message)
                    if message.get("type") == "BackgroundImageMessage" and message.get("rgb_data"):
                        img = Image.open(io.BytesIO(message["rgb_data"])).convert("RGB")
                        self.frames.append(np.asarray(img))
        except Exception:
            pass
        finally:
            self.closed.set()

    def send(self, message: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def send_camera(self, wxyz, position, fov: float = 1.0, width: int = 160, height: int = 120,
                    look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> None:
        self.send({"type": "ViewerCameraMessage", "wxyz": [float(v) for v in wxyz],
                   "position": [float(v) for v in position], "fov": float(fov), "near": 0.01, "far": 100.0,
                   "image_height": int(height), "image_width": int(width), "look_at": [float(v) for v in look_at],
                   "up_direction": [float(v) for v in up]})

    def gui(self, label: str, timeout: float = 30.0) -> str:
        """The uuid of the GUI element labelled `label`, as the page learns it from the server."""
        def find():
            for m in list(self.messages):
                if m.get("type", "").startswith("Gui") and m.get("props", {}).get("label") == label:
                    return m["uuid"]
            return None

        return wait(find, timeout, f"the GUI element '{label}'")

    def click(self, label: str) -> None:
        """A click on the button labelled `label` (what the page sends)."""
        self.send({"type": "GuiUpdateMessage", "uuid": self.gui(label), "updates": {"value": True}})

    def set_value(self, label: str, value) -> None:
        """A new value for the GUI input labelled `label` (sent as is: the server must check it)."""
        self.send({"type": "GuiUpdateMessage", "uuid": self.gui(label), "updates": {"value": value}})

    def wait_frames(self, count: int, timeout: float = 120.0) -> np.ndarray:
        """The newest frame once at least `count` have arrived."""
        until(lambda: len(self.frames) >= count or self.closed.is_set(), timeout, f"{count} frames")
        assert len(self.frames) >= count, f"{len(self.frames)} frames when the connection closed (wanted {count})"
        return self.frames[-1]

    def notifications(self) -> list[str]:
        return [m["props"]["body"] for m in self.messages if m.get("type") == "NotificationShowMessage"]

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self._thread.join(timeout=10)
