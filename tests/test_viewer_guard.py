"""What the viewer's server accepts (issue 14.2): Host and Origin checks (DNS rebinding, other sites'
pages), a cap on connections with no thread per connection, half-open connections timed out, the
size of a client message and of a frame bounded, a render the client abandoned cancelled, and every
bad request or message answered with one log line (no traceback) while the server keeps serving."""

from __future__ import annotations

import contextlib
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from viewer_support import StandInScene, StandInTask, ViserClient, make_rig, wait
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed, InvalidStatus

from ngpkit.viewer.app import Viewer
from ngpkit.viewer.camera import MAX_SIDE, viser_pose
from ngpkit.viewer.guard import HostPolicy, Limits, host_name

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


@pytest.mark.parametrize("bound, host, allowed", [
    ("127.0.0.1", "127.0.0.1:8000", True), ("127.0.0.1", "localhost:8000", True), ("127.0.0.1", "LOCALHOST", True),
    ("127.0.0.1", "[::1]:8000", True), ("127.0.0.1", "app.localhost:9", True), ("127.0.0.1", "localhost.:8000", True),
    ("127.0.0.1", "evil.example:8000", False), ("127.0.0.1", "127.0.0.1.nip.io:8000", False),
    ("127.0.0.1", "10.0.0.5:8000", False), ("127.0.0.1", "", False), ("127.0.0.1", None, False),
    ("127.0.0.1", "a b", False), ("127.0.0.1", "user@127.0.0.1", False), ("127.0.0.1", "[::1]x", False),
    ("127.0.0.1", "127.0.0.1:http", False), ("127.0.0.1", "localhost/evil", False),
    ("192.168.1.20", "192.168.1.20:80", True), ("192.168.1.20", "192.168.1.21:80", False),
    ("0.0.0.0", "10.0.0.5:8000", True), ("0.0.0.0", f"{socket.gethostname()}:1", True),
    ("0.0.0.0", "evil.example", False), ("::", "[fe80::1]:8000", True),
])
def test_host_policy(bound, host, allowed):
    assert HostPolicy(bound).allows_host(host) is allowed


def test_host_names_and_origins():
    assert host_name("[::1]:8000") == "::1" and host_name("Example.COM.:80") == "example.com"
    policy = HostPolicy("127.0.0.1")
    ok = Headers([("Host", "127.0.0.1:8000"), ("Origin", "http://127.0.0.1:8000")])
    assert policy.refusal(ok) is None and policy.refusal(Headers([("Host", "127.0.0.1:8000")])) is None
    for headers, why in (([("Host", "127.0.0.1:8000"), ("Origin", "http://evil.example")], "Origin"),
                         ([("Host", "127.0.0.1:8000"), ("Origin", "http://127.0.0.1:9999")], "Origin"),
                         ([("Host", "127.0.0.1:8000"), ("Origin", "null")], "Origin"),
                         ([("Host", "127.0.0.1:8000"), ("Origin", "file://127.0.0.1:8000")], "Origin"),
                         ([("Host", "127.0.0.1:8000"), ("Host", "evil.example")], "exactly one Host"),
                         ([], "exactly one Host")):
        assert why in policy.refusal(Headers(headers))


@pytest.fixture
def viewer(tmp_path):
    task = StandInTask()
    v = Viewer(task, StandInScene(make_rig()), tmp_path, "127.0.0.1", 0,
               limits=Limits(max_connections=8, open_timeout=1.0)).start()
    v.stand_in = task
    yield v
    v.stop()


def http_status(port: int, headers: list[tuple[str, str]]) -> int:
    """The status of a GET / with exactly these headers (0 when the server closed without answering)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(("GET / HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers) + "\r\n").encode())
        data = b""
        while b"\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ")[1]) if data else 0


def camera(rig, k=0):
    wxyz, position = viser_pose(rig.c2w()[k])
    return wxyz, position, math.radians(50.0)


def test_foreign_hosts_and_origins_are_refused(viewer):
    port = viewer.server.get_port()
    here = f"127.0.0.1:{port}"
    assert http_status(port, [("Host", here)]) == 200
    assert http_status(port, [("Host", f"localhost:{port}")]) == 200
    assert http_status(port, [("Host", f"evil.example:{port}")]) == 403  # DNS rebinding
    assert http_status(port, []) == 403
    assert http_status(port, [("Host", here), ("Host", "evil.example")]) == 403
    assert http_status(port, [("Host", here), ("Origin", "http://evil.example")]) == 403
    with pytest.raises(InvalidStatus, match="403"):
        ViserClient(viewer.url, origin="http://evil.example")  # another site's page opening the socket
    client = ViserClient(viewer.url, origin=None)  # not a browser: no Origin, the right Host
    try:
        client.send_camera(*camera(viewer.rig), 64, 48)
        assert client.wait_frames(1).shape[2] == 3
    finally:
        client.close()
    assert viewer.guard.refused >= 5


def _closed_by_server(s: socket.socket, wait_s: float) -> bool:
    """Whether the server closes `s` within `wait_s` seconds (0: has it already)."""
    s.settimeout(wait_s)
    try:
        return s.recv(1) == b""
    except (TimeoutError, BlockingIOError):
        return False
    except ConnectionError:
        return True


def test_connections_beyond_the_cap_are_closed_while_those_within_it_stay(tmp_path):
    """Ordered by the server's own rule, not by a time: with a handshake timeout far beyond the
    test, the 32 sockets over the cap of 8 are closed, and the 8 are still open after that."""
    viewer = Viewer(StandInTask(), StandInScene(make_rig()), tmp_path, "127.0.0.1", 0,
                    limits=Limits(max_connections=8, open_timeout=600.0)).start()
    port = viewer.server.get_port()
    threads = threading.active_count()
    sockets = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(40)]  # never send a byte
    try:
        assert threading.active_count() <= threads + 1  # no thread per connection
        assert all(_closed_by_server(s, 60.0) for s in sockets[8:])  # beyond the cap: closed
        assert not any(_closed_by_server(s, 0.0) for s in sockets[:8])  # within it: still open
    finally:
        for s in sockets:
            s.close()
        viewer.stop()


def test_half_open_connections_time_out(viewer):
    port = viewer.server.get_port()
    sockets = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(8)]  # never send a byte
    try:
        assert all(_closed_by_server(s, 60.0) for s in sockets)  # closed by the handshake timeout (open_timeout)
    finally:
        for s in sockets:
            s.close()
    assert http_status(port, [("Host", f"127.0.0.1:{port}")]) == 200  # served again once they are gone


def test_an_oversized_message_closes_that_connection_only(viewer):
    big = ViserClient(viewer.url)
    big.ws.send(b"\x00" * (viewer.limits.max_message + 1))
    assert big.closed.wait(10)
    big.close()
    client = ViserClient(viewer.url)
    try:
        client.send_camera(*camera(viewer.rig), 64, 48)
        client.wait_frames(1)
    finally:
        client.close()


def test_frame_size_is_bounded_whatever_the_client_asks(viewer):
    client = ViserClient(viewer.url)
    try:
        client.send_camera(*camera(viewer.rig), 100000, 100000)  # a huge canvas: the frame stays capped
        assert client.wait_frames(2).shape == (384, 384, 3)
        for value in (1e9, 4096, -5, "abc", None):
            client.set_value("Resolution", value)
        wait(lambda: sum("resolution must" in n for n in client.notifications()) >= 3, what="the refusals")
        assert viewer.worker.settings.max_side == 384
        client.set_value("Resolution", MAX_SIDE)
        client.send_camera(*camera(viewer.rig, 1), 100000, 100000)
        wait(lambda: client.frames[-1].shape == (MAX_SIDE, MAX_SIDE, 3), what="a frame at the largest size")
    finally:
        client.close()


def test_a_render_the_client_abandoned_is_cancelled(viewer):
    viewer.worker.band_rays = 384 * 2  # 2 rows per band: a frame is many render calls
    worker, removed = viewer.worker, threading.Event()
    remove_client = worker.remove_client
    worker.remove_client = lambda client_id: (remove_client(client_id), removed.set())
    client = ViserClient(viewer.url)

    def close_the_page(calls: int) -> None:  # during the third band the page goes away mid-frame
        if calls == 3:
            client.close()
            assert removed.wait(30)  # the server has dropped the client before the next band

    viewer.stand_in.on_call = close_the_page
    client.send_camera(*camera(viewer.rig), 64, 64)
    wait(lambda: worker.frames_abandoned >= 1, what="the frame to be abandoned")
    worker.wait_idle()
    assert len(viewer.stand_in.calls) == 3 and worker.frames_abandoned == 1  # not one band more


SERVER = r"""
import json, signal, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from viewer_support import StandInScene, StandInTask, make_rig
from ngpkit.viewer.app import Viewer
viewer = Viewer(StandInTask(), StandInScene(make_rig()), Path(sys.argv[2]), "127.0.0.1", 0).start()
viewer.server.request_share_url = lambda *a, **k: print("SHARE URL REQUESTED", flush=True)
viewer.server.on_client_disconnect(lambda client: print(f"client {client.client_id} gone", flush=True))
print(json.dumps({"url": viewer.url}), flush=True)
try:
    signal.pause()  # until Ctrl-C
except KeyboardInterrupt:
    viewer.stop()
    print("stopped", flush=True)
"""


class Lines:
    """A process's output lines as they come (read by a thread)."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()

    def wait_for(self, matches, timeout: float = 60.0) -> str:
        """The first line for which `matches(line)` is true, once it has come."""
        with self._cond:
            found = self._cond.wait_for(lambda: next((x for x in self.lines if matches(x)), None), timeout)
        assert found, "no such line in:\n" + self.text()
        return found

    def text(self) -> str:
        with self._cond:
            return "".join(self.lines)


def test_bad_requests_and_messages_log_one_line_each(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", SERVER, str(HERE), str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    output = Lines(proc)
    try:
        url = json.loads(output.wait_for(lambda line: line.startswith("{")))["url"]
        port = int(url.rsplit(":", 1)[1].strip("/"))
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:  # not HTTP at all
            s.sendall(b"\x16\x03\x01\x00\xa5\x01\x00 garbage\r\n\r\n")
            s.recv(100)
        http_status(port, [("Host", f"evil.example:{port}")])
        camera_msg = {"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, 0, 4], "fov": 1.0,
                      "near": 0.01, "far": 100.0, "image_height": 48, "image_width": 64, "look_at": [0, 0, 0],
                      "up_direction": [0, 0, 1]}
        bad_messages = [b"garbage", "a text frame", [1, 2, 3], {"type": "NoSuchMessage"},
                        {**camera_msg, "fov": "wide"}, {**camera_msg, "wxyz": "abc"}, {"type": "ViewerCameraMessage"},
                        {"type": "GuiUpdateMessage", "uuid": "no-such-element", "updates": {"value": 1}},
                        {"type": "ShareUrlRequest"}, {"type": "ShareUrlDisconnect"}]
        for message in bad_messages:
            client = ViserClient(url)
            if isinstance(message, dict | list):
                client.send(message)
            else:
                client.ws.send(message)
            # the server reads a connection's messages in order: a frame for a camera sent after the
            # bad message, or its close (logged first) for the bad message, says it has handled it
            with contextlib.suppress(ConnectionClosed):  # closed already: the answer has come
                client.send_camera(*camera(make_rig()), 64, 48)
            wait(lambda c=client: c.frames or c.closed.is_set(), 60, "a frame or the server's close")
            client.close()
        client = ViserClient(url)  # values a page would never send, on a connection that stays open
        client.send_camera([float("nan"), 0, 0, 1], [0, 0, 4])
        client.send({**camera_msg, "fov": 1e300})
        for label, value in (("Resolution", "abc"), ("Resolution", 1e9), ("Output", "normals"), ("Output", 5),
                             ("Preview scale", -1.0), ("FPS", float("inf")), ("File name", 12)):
            client.set_value(label, value)
        client.send({"type": "FileTransferStartUpload", "source_component_uuid": client.gui("File name"),
                     "transfer_uuid": "t1", "filename": "x", "mime_type": "text/plain", "part_count": 1000,
                     "size_bytes": 10**9})
        client.send_camera(*camera(make_rig()), 64, 48)  # and then a good camera still renders
        client.wait_frames(1)
        client.close()
        final = output.wait_for(lambda line: "camera orientation must be 4 finite numbers" in line)
        client_id = re.search(r"client (\d+):", final).group(1)  # the last client's first refusal names it
        output.wait_for(lambda line: line.strip() == f"client {client_id} gone")  # its close handled, then stop
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        out = output.text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert "stopped" in out, out
    assert "Traceback" not in out and "Error in" not in out and "Warning" not in out, out  # one line each
    assert "SHARE URL REQUESTED" not in out  # a client cannot open a public tunnel
    for line in ("refused a request: Host 'evil.example", "closed a client connection after a bad message",
                 "camera orientation must be 4 finite numbers", "camera field of view", "resolution must",
                 "output must be one of", "preview scale must"):
        assert line in out, (line, out)
    assert all(len(line) < 400 for line in out.splitlines())  # one line each, no dumps
