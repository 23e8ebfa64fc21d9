"""The live viewer: its HTTP render endpoint (always), a real headless browser (when chromium is
installed), the fair lock, the Trainer's step lock and `ngp train --view`."""

from __future__ import annotations

import importlib.util
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from tiny_run import TINY_NERF, make_tiny_run

from ngpkit.runs import open_run
from ngpkit.viewer.server import FairLock, ViewerState, make_server, start_in_thread, url_of

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("viewer"))


@pytest.fixture(scope="module")
def server(run_dir):
    opened = open_run(run_dir)
    srv = make_server(ViewerState(opened.task, opened.scene.rig(), title="tiny", method=opened.info.method.name),
                      "127.0.0.1", 0)
    start_in_thread(srv)
    yield srv
    srv.shutdown()
    srv.server_close()


def get(url: str) -> tuple[int, dict, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=60) as res:
            return res.status, dict(res.headers), res.read()
    except urllib.error.HTTPError as err:
        return err.code, dict(err.headers), err.read()


def jpeg(body: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(body)).convert("RGB"), dtype=np.float64)


def test_render_endpoint_over_http(server):
    base = url_of(server)
    assert server.server_address[0] == "127.0.0.1"
    status, headers, page = get(base)
    assert status == 200 and headers["Content-Type"].startswith("text/html") and b"ngpViewer" in page
    status, _, body = get(base + "api/info")
    info = json.loads(body)
    assert status == 200 and info["method"] == "nerf" and info["width"] == 24 and info["radius"] > 0
    frames = []
    for az in (0.0, 120.0):
        status, headers, body = get(base + f"api/render?az={az}&el=25&r={info['radius']}&w=32&h=24")
        assert status == 200 and headers["Content-Type"] == "image/jpeg" and float(headers["X-Render-Ms"]) > 0
        frames.append(jpeg(body))
    assert frames[0].shape == (24, 32, 3)
    assert np.abs(frames[0] - frames[1]).mean() > 1.0  # two poses, two different pictures
    status, _, again = get(base + f"api/render?az=0&el=25&r={info['radius']}&w=32&h=24")
    np.testing.assert_allclose(jpeg(again), frames[0], atol=1)  # renders are deterministic


def test_render_endpoint_accepts_c2w_and_rejects_bad_queries(server, run_dir):
    base = url_of(server)
    opened = open_run(run_dir)
    task, scene = opened.task, opened.scene
    state = ViewerState(task, scene.rig())
    c2w = state.orbit_c2w(40.0, 10.0, state.radius)
    query = ",".join(f"{v:.9g}" for v in c2w.reshape(-1))
    status, _, by_matrix = get(base + f"api/render?c2w={query}&w=16&h=16")
    _, _, by_orbit = get(base + f"api/render?az=40&el=10&r={state.radius}&w=16&h=16")
    assert status == 200
    np.testing.assert_allclose(jpeg(by_matrix), jpeg(by_orbit), atol=2)
    status, _, depth = get(base + "api/render?az=40&el=10&w=16&h=16&output=depth")
    assert status == 200 and np.abs(jpeg(depth) - jpeg(by_orbit)).mean() > 1.0
    for bad, message in (("az=x", b"'az' must be a number"), ("w=0", b"w and h must lie"),
                         ("w=99999", b"w and h must lie"), ("output=normals", b"output must be"),
                         ("c2w=1,2,3", b"c2w must be 16"), ("r=-1", b"r must be positive")):
        status, _, body = get(base + "api/render?" + bad)
        assert status == 400 and message in body, bad
    assert get(base + "nothing-here")[0] == 404


def browser_missing_reason() -> str | None:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from viewer_browser_check import find_browser
    finally:
        sys.path.pop(0)
    if find_browser() is None:
        return "chromium / chromedriver not installed (apt-get install -y chromium chromium-driver)"
    if importlib.util.find_spec("selenium") is None:
        return "selenium not installed (pip install selenium)"
    return None


def test_viewer_in_headless_browser(run_dir):
    reason = browser_missing_reason()
    if reason and os.environ.get("NGPKIT_REQUIRE_BROWSER"):
        pytest.fail(f"NGPKIT_REQUIRE_BROWSER is set but {reason}")
    if reason:
        pytest.skip(reason)
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "viewer_browser_check.py"), str(run_dir)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "viewer browser check passed" in out.stdout
    assert re.search(r"\d+ coarse while dragging", out.stdout)


def test_fair_lock_serves_waiters_in_order():
    lock = FairLock()
    done = []
    stop = threading.Event()

    def trainer():  # re-acquires as soon as it releases, like the training loop
        while not stop.is_set() and len(done) < 300:
            with lock:
                done.append(len(done))
                time.sleep(0.01)

    t = threading.Thread(target=trainer)
    t.start()
    while len(done) < 5:
        time.sleep(0.001)
    start = len(done)
    with lock:
        got_at = len(done)
    stop.set()
    t.join()
    assert got_at - start <= 2  # served at the trainer's next release, not when its loop ends (300)


def test_fair_lock_hands_over_in_arrival_order():
    lock = FairLock()
    order = []

    def worker(name):
        with lock:
            order.append(name)

    lock.acquire()
    threads = []
    for k, name in enumerate("CAB"):
        threads.append(threading.Thread(target=worker, args=(name,)))
        threads[-1].start()
        while lock.waiting < k + 1:  # queued before the next one starts
            time.sleep(0.001)
    lock.release()
    for t in threads:
        t.join(timeout=10)
    assert order == ["C", "A", "B"]


def test_trainer_holds_the_step_lock_during_each_step(run_dir):
    import torch
    from tiny_run import trainer

    class CountingLock:
        def __init__(self):
            self.entered = 0
            self.held = False

        def __enter__(self):
            assert not self.held
            self.held = True
            self.entered += 1

        def __exit__(self, *exc):
            self.held = False

    task = open_run(run_dir).task
    held_during_step = []
    original = task.train_step

    def step(*a, **k):
        held_during_step.append(lock.held)
        return original(*a, **k)

    task.train_step = step
    lock = CountingLock()
    locked = trainer(task, run_dir.parent / "locked", 5)
    locked.step_lock = lock
    locked.fit()
    assert held_during_step == [True] * 5
    assert lock.entered == 6  # five steps and the final validation
    assert torch.is_grad_enabled()


def test_train_with_live_viewer(run_dir, tmp_path):
    data = run_dir.parent / "scene"
    sets = []
    for key, value in TINY_NERF.items():
        sets += ["--set", f"{key}={value}"]
    cmd = [sys.executable, "-m", "ngpkit.cli", "train", str(data), "--method", "nerf", *sets, "--steps", "100000",
           "--out", str(tmp_path / "live"), "--no-progress", "--view", "--port", "0"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
    try:
        url = None
        lines = []
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.match(r"viewer: (http://127\.0\.0\.1:\d+/)", line)
            url = m.group(1) if m else None
        assert url, "".join(lines)
        status, _, first = get(url + "api/render?az=10&el=20&w=16&h=16")
        time.sleep(1.0)  # training goes on between the two frames
        status2, _, second = get(url + "api/render?az=10&el=20&w=16&h=16")
        assert status == status2 == 200 and jpeg(first).shape == (16, 16, 3)
        assert np.abs(jpeg(first) - jpeg(second)).mean() > 0.0  # same pose, newer weights
        proc.send_signal(signal.SIGINT)  # stops training (checkpoint) ...
        rest = ""
        deadline = time.monotonic() + 60
        while "press Ctrl-C" not in rest and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            rest += line
        assert "interrupted at step" in rest and "press Ctrl-C" in rest, rest
        assert get(url + "api/render?az=10&el=20&w=8&h=8")[0] == 200  # still serving the trained model
        proc.send_signal(signal.SIGINT)  # ... and the viewer
        assert proc.wait(timeout=30) == 130  # the training was interrupted (its checkpoint saved)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (tmp_path / "live" / "checkpoint.pt").is_file()
