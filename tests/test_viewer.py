"""The live viewer end to end: a real headless browser (required in CI), `ngp view` and
`ngp train --view` as subprocesses driven over the websocket, their start-up errors, the fair step
lock and the Trainer holding it."""

from __future__ import annotations

import importlib.util
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from tiny_run import TINY_NERF, make_tiny_run
from viewer_support import ViserClient

from ngpkit.runs import open_run
from ngpkit.viewer.camera import viser_pose
from ngpkit.viewer.lock import FairLock

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("viewer"))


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
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "viewer browser check passed" in out.stdout
    assert re.search(r"\d+% of the canvas shows it", out.stdout)  # the page shows the rendered frame
    assert re.search(r"[1-9]\d* coarse while dragging", out.stdout)  # moving the camera renders new views
    assert "Traceback" not in out.stdout + out.stderr


def start(cmd: list[str]) -> tuple[subprocess.Popen, str, list[str]]:
    """Start an `ngp` subprocess that serves the viewer; (process, viewer URL, output lines so far)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "ngpkit.cli", *cmd], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
    lines, url = [], None
    deadline = time.monotonic() + 180
    while url is None and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.match(r"viewer: (http://127\.0\.0\.1:\d+/)", line)
        url = m.group(1) if m else None
    if url is None:
        proc.kill()
        raise AssertionError("no viewer address in:\n" + "".join(lines))
    return proc, url, lines


def read_until(proc: subprocess.Popen, text: str, timeout: float = 120.0) -> str:
    """Output of `proc` up to and including the line holding `text` (or up to its end)."""
    found = threading.Event()
    out: list[str] = []

    def reader() -> None:
        for line in proc.stdout:
            out.append(line)
            if text in line:
                found.set()
                return
        found.set()

    threading.Thread(target=reader, daemon=True).start()
    found.wait(timeout)
    return "".join(out)


def first_camera(run_dir: Path):
    rig = open_run(run_dir).scene.rig()
    wxyz, position = viser_pose(rig.c2w()[0])
    return wxyz, position, math.radians(rig.reference_fov_y())


def test_view_command_serves_the_run(run_dir):
    wxyz, position, fov = first_camera(run_dir)
    proc, url, _ = start(["view", str(run_dir), "--port", "0"])
    try:
        import urllib.request

        with urllib.request.urlopen(url, timeout=30) as res:
            assert res.status == 200 and b"<html" in res.read().lower()  # viser's page
        client = ViserClient(url)
        client.send_camera(wxyz, position, fov, 48, 32)
        assert client.wait_frames(1).shape == (64, 96, 3)  # a preview at once (a quarter of 384 px) ...
        assert client.wait_frames(2).shape == (256, 384, 3)  # ... then the full frame
        client.set_value("Resolution", 64)
        assert client.wait_frames(3).shape == (43, 64, 3)
        client.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
        rest = proc.stdout.read()
        assert "Traceback" not in rest, rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_view_command_start_up_errors(run_dir):
    import socket

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        for extra, message in ((["--host", "203.0.113.9"], "cannot listen on 203.0.113.9"),
                               (["--port", "70000"], "port 70000 is not in 0..65535"),
                               (["--port", str(busy.getsockname()[1])], "cannot listen on 127.0.0.1"),
                               (["--host", "no-such-host.invalid"], "cannot resolve --host")):
            out = subprocess.run([sys.executable, "-m", "ngpkit.cli", "view", str(run_dir), *extra],
                                 capture_output=True, text=True, timeout=180, cwd=ROOT)
            assert out.returncode == 2 and message in out.stderr, (extra, out.stderr)
            assert "Traceback" not in out.stderr
    finally:
        busy.close()


def test_train_with_live_viewer(run_dir, tmp_path):
    data = run_dir.parent / "scene"
    wxyz, position, fov = first_camera(run_dir)
    sets = []
    for key, value in TINY_NERF.items():
        sets += ["--set", f"{key}={value}"]
    proc, url, _ = start(["train", str(data), "--method", "nerf", *sets, "--steps", "100000",
                          "--out", str(tmp_path / "live"), "--no-progress", "--view", "--port", "0"])
    try:
        client = ViserClient(url)
        client.set_value("Resolution", 32)  # small frames: the test is about training and serving
        client.send_camera(wxyz, position, fov, 32, 24)
        first = client.wait_frames(2)  # preview and full frame
        second = client.wait_frames(4)  # re-rendered while training: same pose, newer weights
        assert first.shape == second.shape and np.abs(first.astype(float) - second).mean() > 0.0
        proc.send_signal(signal.SIGINT)  # stops training (checkpoint) ...
        rest = read_until(proc, "press Ctrl-C")
        assert "checkpoint saved" in rest and "press Ctrl-C" in rest, rest
        shown = len(client.frames)
        client.send_camera(wxyz, [p * 1.1 for p in position], fov, 32, 24)
        client.wait_frames(shown + 1)  # still serving the trained model
        client.close()
        proc.send_signal(signal.SIGINT)  # ... and the viewer
        assert proc.wait(timeout=60) == 130  # the training was interrupted (its checkpoint saved)
        assert "Traceback" not in rest + proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (tmp_path / "live" / "checkpoint.pt").is_file()


def test_fair_lock_serves_waiters_in_order():
    lock = FairLock()
    done = []
    holding = threading.Event()

    def trainer():  # re-acquires as soon as it releases, like the training loop
        while len(done) < 300:
            with lock:
                done.append(len(done))
                if len(done) == 5:  # the viewer asks for the lock during this hold
                    holding.set()
                    assert lock.wait_for_waiters(1, timeout=30)

    t = threading.Thread(target=trainer)
    t.start()
    assert holding.wait(30)
    with lock:
        got_at = len(done)
    t.join()
    assert got_at == 5  # served at the trainer's next release, not when its loop ends (300)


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
        assert lock.wait_for_waiters(k + 1, timeout=10)  # queued before the next one starts
    lock.release()
    for t in threads:
        t.join(timeout=10)
    assert order == ["C", "A", "B"]


def test_fair_lock_survives_an_interrupted_waiter():
    """Ctrl-C in a thread queued for the lock (KeyboardInterrupt in the main thread) must not
    leave its ticket behind: the next waiter still gets the lock."""
    lock = FairLock()
    lock.acquire()

    def interrupt_once_queued() -> None:
        if lock.wait_for_waiters(1, timeout=30):
            os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=interrupt_once_queued)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    sender.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            lock.acquire()  # queued behind the holder, interrupted
    finally:
        signal.signal(signal.SIGINT, previous)
        sender.join()
    got = threading.Event()

    def waiter():
        with lock:
            got.set()

    t = threading.Thread(target=waiter)
    t.start()
    lock.release()
    t.join(timeout=10)
    assert got.is_set() and lock.waiting == 0


def test_fair_lock_sees_a_ctrl_c_that_another_thread_received():
    """Linux may hand a process-directed SIGINT (Ctrl-C) to any thread; a main thread queued for
    the lock must raise KeyboardInterrupt while the holder still holds it, not wait for ever for a
    notification (the hang a plain Condition.wait() has)."""
    lock = FairLock()
    lock.acquire()
    interrupted, released = threading.Event(), threading.Event()

    def interrupt_through_this_thread() -> None:
        if lock.wait_for_waiters(1, timeout=30):
            signal.pthread_kill(threading.get_ident(), signal.SIGINT)  # this thread takes it, not the main one
        if not interrupted.wait(30):  # only so that a hang ends: the holder gives the lock up
            released.set()
            lock.release()

    sender = threading.Thread(target=interrupt_through_this_thread)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    sender.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            lock.acquire()
        interrupted.set()
    finally:
        signal.signal(signal.SIGINT, previous)
        interrupted.set()
        sender.join()
    assert not released.is_set()  # raised while queued, not once the holder let go
    assert lock.waiting == 0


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
