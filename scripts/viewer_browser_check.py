"""Check the live viewer in a real headless browser: load the page, drag the camera, and verify
that the picture changes, that coarse frames were shown while moving and a full-resolution
frame once the camera stopped.

Needs Debian's chromium and chromium-driver (`apt-get install -y chromium chromium-driver`) and
the selenium package (`pip install selenium`). Usage:

    python scripts/viewer_browser_check.py RUN            # a trained run directory
    python scripts/viewer_browser_check.py --synthetic    # trains a tiny NeRF first (seconds)

Exit status 0 when every check passes; otherwise the failed check is printed and the status is 1.
"""

from __future__ import annotations

import argparse
import base64
import io
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHROME_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=900,900"]


def find_browser() -> tuple[str, str] | None:
    """(chromium binary, chromedriver binary), or None when either is missing."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


def tiny_run(root: Path) -> Path:
    """A tiny trained NeRF run on a synthetic scene (the tests' helper, re-created here so the script
    stands alone)."""
    import torch

    from ngpkit.data import load_scene
    from ngpkit.data.normalize import apply_normalization
    from ngpkit.data.synthetic import generate
    from ngpkit.run import RunInfo, write_run_config
    from ngpkit.tasks import get_method
    from ngpkit.train import TrainConfig, Trainer

    data = generate(root / "scene", res=32, views=8)
    method = get_method("nerf")
    scene = load_scene(data)
    norm = method.normalize(scene)
    config = method.config_cls(depth=2, width=32, skip_layer=0, n_coarse=8, n_fine=8, rays=64, val_views=1)
    train = TrainConfig(**{**method.train_defaults, "steps": 30, "val_every": 0}, lr=5e-3, progress=False,
                        tensorboard=False, checkpoint_every=0)
    run_dir = root / "run"
    write_run_config(run_dir, RunInfo(method, config, train, data.resolve(), 1, norm))
    Trainer(method.build(apply_normalization(scene, norm), config, torch.device("cpu")), train, run_dir).fit()
    return run_dir


def canvas_pixels(driver) -> np.ndarray:
    """The page's canvas as an (H, W, 3) uint8 array (read back through toDataURL)."""
    from PIL import Image

    url = driver.execute_script("return document.getElementById('view').toDataURL('image/png');")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))


def wait_for(driver, script: str, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def check(run_dir: Path, timeout: float = 60.0) -> list[str]:
    """Run every check against a viewer of `run_dir` served on a free local port; returns the log
    lines. Raises AssertionError on the first failure."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains

    from ngpkit.runs import open_run
    from ngpkit.viewer.server import ViewerState, make_server, start_in_thread, url_of

    found = find_browser()
    if found is None:
        raise AssertionError("chromium and chromedriver are not installed")
    opened = open_run(run_dir)
    state = ViewerState(opened.task, opened.scene.rig(), title=run_dir.name, method=opened.info.method.name)
    server = make_server(state, "127.0.0.1", 0)
    start_in_thread(server)
    log = [f"viewer at {url_of(server)}"]
    scratch = tempfile.TemporaryDirectory(prefix="ngp-chromium-")  # profile and temp files, removed after
    options = webdriver.ChromeOptions()
    options.binary_location = found[0]
    for flag in CHROME_FLAGS + [f"--user-data-dir={scratch.name}/profile"]:
        options.add_argument(flag)
    service = Service(executable_path=found[1], env={**os.environ, "TMPDIR": scratch.name})
    try:
        driver = webdriver.Chrome(service=service, options=options)
    except BaseException:
        server.shutdown()
        server.server_close()
        scratch.cleanup()
        raise
    try:
        driver.set_page_load_timeout(timeout)
        driver.get(url_of(server))
        wait_for(driver, "return window.ngpViewer && window.ngpViewer.fullFrames >= 1", timeout, "the first frame")
        before = canvas_pixels(driver)
        width = driver.execute_script("return document.getElementById('view').width;")
        log.append(f"first frame: {before.shape[1]}x{before.shape[0]}, canvas width {width}")
        full_before = driver.execute_script("return window.ngpViewer.fullFrames;")
        canvas = driver.find_element("id", "view")
        chain = ActionChains(driver).move_to_element(canvas).click_and_hold()
        for _ in range(8):  # a drag of 8 steps: about 96 degrees of azimuth, some elevation
            chain = chain.move_by_offset(30, 4).pause(0.05)
        chain.release().perform()
        wait_for(driver, f"return window.ngpViewer.fullFrames > {full_before} && !window.ngpViewer.busy", timeout,
                 "the refined frame after the drag")
        time.sleep(0.5)  # the settle timer may queue one more full frame
        wait_for(driver, "return !window.ngpViewer.busy", timeout, "the last render")
        after = canvas_pixels(driver)
        frames = driver.execute_script("return window.ngpViewer.frames;")
        errors = driver.execute_script("return window.ngpViewer.errors;")
        low = [f for f in frames if not f["full"]]
        last = frames[-1]
        diff = float(np.abs(after.astype(np.float64) - before).mean())
        log.append(f"{len(frames)} frames: {len(low)} coarse while dragging "
                   f"({low[0]['w'] if low else '-'} px wide), last {last['w']}x{last['h']} full={last['full']}")
        log.append(f"azimuth {frames[0]['az']:.1f} -> {last['az']:.1f} deg; mean |pixel change| {diff:.2f} / 255")
        assert errors == 0, f"the page reported {errors} failed renders"
        assert low, "no coarse frame was requested while the camera moved"
        assert all(f["w"] < last["w"] for f in low), "coarse frames were not smaller than the full frame"
        assert last["full"] and last["w"] == width, "the last frame is not at full resolution"
        assert abs(last["az"] - frames[0]["az"]) > 10, "dragging did not move the camera"
        assert diff > 1.0, "the rendered image did not change after dragging"
    finally:
        driver.quit()
        server.shutdown()
        server.server_close()
        scratch.cleanup()
    return log


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", nargs="?", type=Path, help="trained run directory")
    parser.add_argument("--synthetic", action="store_true", help="train a tiny NeRF on a synthetic scene first")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for each frame")
    args = parser.parse_args(argv)
    if (args.run is None) == (not args.synthetic):
        parser.error("give a RUN directory or --synthetic")
    with tempfile.TemporaryDirectory(prefix="ngp-viewer-check-") as tmp:
        run_dir = tiny_run(Path(tmp)) if args.synthetic else args.run
        try:
            lines = check(run_dir, args.timeout)
        except AssertionError as exc:
            print(f"FAILED: {exc}")
            return 1
    for line in lines:
        print(line)
    print("viewer browser check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
