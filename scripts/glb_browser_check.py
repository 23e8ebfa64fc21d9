"""Check a textured GLB: it opens in trimesh, and ngpkit's own WebGL viewer (the one `ngp capture`'s
page uses, ngpkit/capture/glb_viewer.js) draws it in headless Chromium from a page opened from
the file system. Prints the mesh's figures and the drawn canvas's pixel statistics, and saves
the canvas as shown on screen with --shot.

Needs Debian's chromium and chromium-driver and selenium, as scripts/viewer_browser_check.py
(whose browser flags it uses). Usage:

    python scripts/glb_browser_check.py MESH.glb [--shot canvas.png]

Exit status 0 when the canvas shows the mesh (not one flat colour), else 1 with the reason.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from viewer_browser_check import CHROME_FLAGS, find_browser  # noqa: E402

BACKGROUND = (43, 46, 54)  # the viewer's clear colour (0.17, 0.18, 0.21) in 8 bits


@contextlib.contextmanager
def browser(timeout: float = 120.0) -> Iterator:
    """A headless Chromium (selenium) with a profile of its own, closed at the end."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    found = find_browser()
    if found is None:
        raise AssertionError("chromium and chromedriver are not installed")
    with tempfile.TemporaryDirectory(prefix="ngp-glb-check-") as scratch:
        options = webdriver.ChromeOptions()
        options.binary_location = found[0]
        for flag in CHROME_FLAGS + [f"--user-data-dir={scratch}/profile", "--allow-file-access-from-files",
                                    "--autoplay-policy=no-user-gesture-required"]:
            options.add_argument(flag)
        service = Service(executable_path=found[1], env={**os.environ, "TMPDIR": scratch})
        driver = webdriver.Chrome(service=service, options=options)
        try:
            driver.set_page_load_timeout(timeout)
            yield driver
        finally:
            driver.quit()


def wait_for(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value or time.monotonic() > deadline:
            if not value:
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
            return value
        time.sleep(0.1)


def viewer_state(driver, canvas_id: str = "mesh-view", timeout: float = 120.0) -> tuple[str, str]:
    """(the canvas's data-state once it is "drawn" or "error", the status line's text)."""
    state = wait_for(lambda: driver.execute_script(
        f"var c = document.getElementById('{canvas_id}'); var s = c && c.dataset.state;"
        "return s === 'drawn' || s === 'error' ? s : null;"), timeout, "the GLB viewer to draw")
    return state, driver.execute_script("var s = document.getElementById('mesh-status'); return s ? s.textContent : '';")


def element_shot(driver, element) -> np.ndarray:
    """The element as it shows on screen, (H, W, 3) uint8: scrolled into view, cropped from a screenshot."""
    from PIL import Image

    driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", element)
    time.sleep(0.3)  # a repaint after the scroll
    r = driver.execute_script("var r = arguments[0].getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom];",
                              element)
    shot = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    ratio = shot.width / driver.execute_script("return window.innerWidth;")
    return np.asarray(shot.crop(tuple(round(v * ratio) for v in r)))


def pixel_stats(image: np.ndarray) -> dict:
    """Mean and standard deviation over the pixels (all channels), per channel, and the share of
    pixels that are not the viewer's background."""
    pixels = image.reshape(-1, 3).astype(np.float64)
    covered = np.abs(pixels - np.array(BACKGROUND)).max(axis=1) > 12
    return {"size": [int(image.shape[1]), int(image.shape[0])], "mean": round(float(pixels.mean()), 2),
            "std": round(float(pixels.std()), 2), "channel_mean": [round(float(v), 2) for v in pixels.mean(0)],
            "channel_std": [round(float(v), 2) for v in pixels.std(0)], "covered": round(float(covered.mean()), 4),
            "distinct_colours": int(len(np.unique(image.reshape(-1, 3), axis=0)))}


def check_glb(glb: Path, shot: Path | None = None, timeout: float = 120.0) -> list[str]:
    """Open `glb` in trimesh and in the viewer; returns the log lines. AssertionError when either fails."""
    import trimesh
    from PIL import Image

    from ngpkit.capture.page import write_mesh_page

    mesh = trimesh.load(glb, force="mesh", process=False)
    texture = mesh.visual.material.baseColorTexture
    log = [f"trimesh: {len(mesh.vertices):,} vertices, {len(mesh.faces):,} faces, texture "
           f"{texture.size[0]}x{texture.size[1]}, extent {np.round(mesh.extents, 3).tolist()}"]
    with tempfile.TemporaryDirectory(prefix="ngp-glb-page-") as folder, browser(timeout) as driver:
        page = write_mesh_page(Path(folder), glb)
        driver.get(page.as_uri())
        state, status = viewer_state(driver, timeout=timeout)
        assert state == "drawn", f"the viewer did not draw the mesh: {status}"
        image = element_shot(driver, driver.find_element("id", "mesh-view"))
    stats = pixel_stats(image)
    log.append(f"viewer: {status}")
    log.append(f"canvas {stats['size'][0]}x{stats['size'][1]}: mean {stats['mean']}, std {stats['std']}, per channel "
               f"mean {stats['channel_mean']} std {stats['channel_std']}; {100 * stats['covered']:.1f}% of the "
               f"pixels off the background, {stats['distinct_colours']:,} distinct colours")
    if shot is not None:
        Image.fromarray(image).save(shot)
        log.append(f"screenshot: {shot}")
    assert stats["covered"] > 0.02 and stats["std"] > 5.0, f"the canvas is blank: {stats}"
    return log


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("glb", type=Path, help="a textured .glb (ngp export mesh --texture --format glb)")
    parser.add_argument("--shot", type=Path, help="save the canvas as shown (PNG)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the browser")
    args = parser.parse_args()
    try:
        for line in check_glb(args.glb, args.shot, args.timeout):
            print(line, flush=True)
    except AssertionError as exc:
        print(f"glb browser check failed: {exc}", flush=True)
        return 1
    print("glb browser check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
