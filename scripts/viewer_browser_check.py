"""Check the live viewer (viser) in a real headless Chromium while a tiny model trains.

1. The page shows the rendered image: a screenshot of the page's 3D canvas matches the last frame
   the server sent to that page (and matches it better than a frame of another view).
2. Pause: clicking "Pause training" stops the optimizer between steps.
3. Moving the camera renders a new view: a drag on the canvas sends new cameras, coarse previews
   come back while it moves, then a full frame of the new pose, and the screenshot now matches that
   new frame.
4. The camera-path editor: "Add keyframe" at two views and "Save camera path" write a camera-path
   JSON that `ngp render --path file` reads back to those two poses.
5. Resume: clicking "Resume training" lets the optimizer go on.

Needs Debian's chromium and chromium-driver (`apt-get install -y chromium chromium-driver`) and
selenium (`pip install selenium`). Usage:

    python scripts/viewer_browser_check.py RUN            # a trained radiance run directory
    python scripts/viewer_browser_check.py --synthetic    # trains a tiny NeRF first (seconds)

Exit status 0 when every check passes; otherwise the failed check is printed and the status is 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CHROME_FLAGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
                "--window-size=1000,720"]


def find_browser() -> tuple[str, str] | None:
    """(chromium binary, chromedriver binary), or None when either is missing."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


def tiny_run(root: Path) -> Path:
    """A tiny NeRF trained for 30 steps on a synthetic scene (as the tests' helper does)."""
    from ngpkit.data.synthetic import generate
    from ngpkit.runs import start_session
    from ngpkit.tasks import build_config, get_method

    data = generate(root / "scene", res=32, views=8)
    method = get_method("nerf")
    config = build_config(method, overrides={
        "model.layers": 2, "model.width": 32, "model.skip_layer": 0, "sampler.n_coarse": 8, "sampler.n_fine": 8,
        "sampler.rays": 64, "loop.val_views": 1, "data.path": str(data.resolve()), "optim.lr": 5e-3,
        "loop.steps": 30, "loop.val_every": 0, "loop.progress": False, "loop.tensorboard": False,
        "loop.checkpoint_every": 0})
    session = start_session(method, config, root / "run")
    session.fit()
    return session.run_dir


def wait_for(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def canvas_shot(driver):
    """(the 3D canvas as it shows on screen (H, W, 3) uint8, the canvas element)."""
    from PIL import Image

    canvases = driver.find_elements("tag name", "canvas")
    canvas = max(canvases, key=lambda c: c.size["width"] * c.size["height"])
    shot = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    ratio = shot.width / driver.execute_script("return window.innerWidth;")
    r = canvas.rect
    box = tuple(round(v * ratio) for v in (r["x"], r["y"], r["x"] + r["width"], r["y"] + r["height"]))
    return np.asarray(shot.crop(box)), canvas


def agreement(shot: np.ndarray, frame: np.ndarray) -> float:
    """Fraction of screen pixels within 24 / 255 (channel mean) of `frame` stretched over the canvas, as
    the page draws it. The panel and the drawn cameras cover part of the canvas, so 1 is not reached."""
    from PIL import Image

    stretched = np.asarray(Image.fromarray(frame).resize((shot.shape[1], shot.shape[0]), Image.BILINEAR))
    diff = np.abs(shot.astype(np.float64) - stretched).mean(axis=-1)
    return float((diff < 24).mean())


def settled_shot(driver, frame: np.ndarray, timeout: float, enough: float = 0.85):
    """(screenshot, canvas element, agreement) once the canvas shows `frame` on `enough` of its
    pixels, or the best screenshot of `timeout` seconds: software WebGL under load paints seconds
    after a frame arrives."""
    deadline = time.monotonic() + timeout
    best = None
    while best is None or (best[2] < enough and time.monotonic() < deadline):
        shot, canvas = canvas_shot(driver)
        match = agreement(shot, frame)
        if best is None or match > best[2]:
            best = (shot, canvas, match)
        time.sleep(0.25)
    return best


def discrimination(shot: np.ndarray, frame: np.ndarray, other: np.ndarray) -> tuple[float, float, float]:
    """On the canvas pixels where `frame` and `other` differ (by over 48 / 255), the fractions that
    show `frame` and that show `other`, and the share of such pixels."""
    from PIL import Image

    size = (shot.shape[1], shot.shape[0])
    a, b = (np.asarray(Image.fromarray(f).resize(size, Image.BILINEAR)).astype(np.float64) for f in (frame, other))
    mask = np.abs(a - b).mean(axis=-1) > 48
    if not mask.any():
        return 0.0, 0.0, 0.0
    near_a = np.abs(shot - a).mean(axis=-1)[mask] < 24
    near_b = np.abs(shot - b).mean(axis=-1)[mask] < 24
    return float(near_a.mean()), float(near_b.mean()), float(mask.mean())


def button(driver, label: str):
    return driver.find_element("xpath", f"//button[normalize-space(.)='{label}']")


def rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def check(run_dir: Path, timeout: float = 90.0, shots: Path | None = None) -> list[str]:
    """Run every check against a viewer of `run_dir` (training on) served on a free local port;
    returns the log lines (and saves the screenshots and frames compared into `shots`). Raises
    AssertionError on the first failure."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains

    from ngpkit.cameras.path_file import load_camera_path
    from ngpkit.runs import open_run
    from ngpkit.train import Trainer
    from ngpkit.viewer.app import Viewer
    from ngpkit.viewer.lock import FairLock

    found = find_browser()
    if found is None:
        raise AssertionError("chromium and chromedriver are not installed")
    scratch = tempfile.TemporaryDirectory(prefix="ngp-viewer-check-")  # browser profile, training output, paths
    out_dir = Path(scratch.name) / "out"
    opened = open_run(run_dir)
    task, scene = opened.task, opened.scene
    config = opened.info.config
    lock = FairLock()
    loop = dataclasses.replace(config.loop, steps=10**7, max_minutes=None, val_every=0, val_minutes=None,
                               progress=False, tensorboard=False, checkpoint_every=0)
    trainer = Trainer(task, loop, config.optim, out_dir, validator=lambda step, out: {}, step_lock=lock)
    viewer = Viewer(task, scene, out_dir, "127.0.0.1", 0, lock=lock, trainer=trainer, title=run_dir.name,
                    method=opened.info.method.name).start()
    training = threading.Thread(target=trainer.fit, name="training", daemon=True)
    training.start()
    log = [f"viewer at {viewer.url}"]
    options = webdriver.ChromeOptions()
    options.binary_location = found[0]
    for flag in CHROME_FLAGS + [f"--user-data-dir={scratch.name}/profile"]:
        options.add_argument(flag)
    service = Service(executable_path=found[1], env={**os.environ, "TMPDIR": scratch.name})
    driver = None
    try:
        driver = webdriver.Chrome(service=service, options=options)
        driver.set_page_load_timeout(timeout)
        driver.get(viewer.url)
        worker = viewer.worker
        client_id = wait_for(lambda: next(iter(viewer.server.get_clients()), None) is not None
                             and [next(iter(viewer.server.get_clients()))], timeout, "the page to connect")[0]

        def full_frame(after: int = 0):
            frames = worker.frames_of(client_id)
            return frames[-1] if frames and frames[-1].full and worker.frames_sent > after else None

        # 2. pause (first, so that the frames compared below come from fixed weights)
        wait_for(lambda: trainer.step > 3, timeout, "training steps")
        button(driver, "Pause training").click()
        wait_for(lambda: viewer.training.paused, timeout, "the pause to take effect")
        clicked = trainer.step
        wait_for(trainer.held.is_set, timeout, "the step in flight to finish")
        held = trainer.step
        time.sleep(2.0)
        assert trainer.step == held, f"training went on while paused ({held} -> {trainer.step})"
        assert held <= clicked + 1, f"{held - clicked} steps after the pause (at most the one in flight)"
        wait_for(lambda: button(driver, "Resume training"), timeout, "the Resume button")
        log.append(f"paused at step {held}: no step in 2 s")

        # 1. the page shows the rendered frame (with the cameras and box, drawn over it, hidden)
        driver.find_element("xpath", "//label[normalize-space(.)='Show cameras and box']").click()
        wait_for(lambda: viewer.box is None or not viewer.box.visible, timeout, "the overlays to hide")
        log.append(f"overlays hidden: {sum(not h.visible for _, h in viewer.frustums)} of {len(viewer.frustums)} frustums")
        def settled_full_frame():
            # the frame the page shows once no new one comes (one may still be in flight from
            # the weights at the pause): a full frame, and none sent in the 1.5 s after it
            sent = worker.frames_sent
            time.sleep(1.5)
            return full_frame() if worker.frames_sent == sent else None

        first = wait_for(settled_full_frame, timeout, "the first full frame, and no newer one")
        std = float(first.image.std())
        assert std > 3.0, f"the rendered frame is flat (std {std:.1f})"
        shot, canvas, match_first = settled_shot(driver, first.image, timeout)
        log.append(f"first frame {first.image.shape[1]}x{first.image.shape[0]}; canvas {shot.shape[1]}x{shot.shape[0]}; "
                   f"{100 * match_first:.0f}% of the canvas shows it")
        assert match_first > 0.4, f"the canvas does not show the rendered frame ({100 * match_first:.0f}% agree)"

        # 4a. keyframe at the first view
        button(driver, "Add keyframe").click()
        wait_for(lambda: len(viewer.editor.path.keyframes) == 1, timeout, "the first keyframe")

        # 3. drag: coarse previews while moving, then a full frame of the new view on screen
        sent_before = len(worker.sent)
        count_before = worker.frames_sent
        chain = ActionChains(driver).move_to_element_with_offset(canvas, -canvas.size["width"] // 4, 0).click_and_hold()
        for _ in range(10):
            chain = chain.move_by_offset(20, 3).pause(0.08)
        chain.release().perform()

        def moved_full():
            frame = full_frame(count_before)
            return frame if frame is not None and rotation_deg(frame.view.c2w, first.view.c2w) > 5.0 else None

        second = wait_for(moved_full, timeout, "a full frame of the dragged camera")
        time.sleep(1.0)
        second = full_frame()
        sent = list(worker.sent)[sent_before:]
        previews = [s for s in sent if not s[3]]
        angle = rotation_deg(second.view.c2w, first.view.c2w)
        shot2, _, _ = settled_shot(driver, second.image, timeout)
        match_new, match_old = agreement(shot2, second.image), agreement(shot2, first.image)
        change = float(np.abs(shot2.astype(np.float64) - shot).mean())
        log.append(f"drag turned the camera {angle:.1f} deg: {len(previews)} coarse while dragging "
                   f"({previews[0][1] if previews else '-'} px wide), then {second.image.shape[1]}x{second.image.shape[0]}")
        log.append(f"canvas after the drag: {100 * match_new:.0f}% shows the new frame, {100 * match_old:.0f}% the old; "
                   f"mean |pixel change| {change:.1f} / 255")
        before_new, before_old, _ = discrimination(shot, first.image, second.image)
        after_new, after_old, share = discrimination(shot2, second.image, first.image)
        log.append(f"where the two frames differ ({100 * share:.0f}% of the canvas): before the drag {100 * before_new:.0f}% "
                   f"show the first frame ({100 * before_old:.0f}% the second), after it {100 * after_new:.0f}% the second "
                   f"({100 * after_old:.0f}% the first)")
        if shots is not None:
            from PIL import Image

            for name, img in (("before.png", shot), ("after.png", shot2), ("frame1.png", first.image),
                              ("frame2.png", second.image)):
                Image.fromarray(img).save(shots / name)
        assert previews and all(s[1] < second.image.shape[1] for s in previews), "no coarse frames while dragging"
        assert share > 0.02, "the two views render (almost) the same picture"
        assert match_new > 0.4 and after_new > 0.5 and after_new > 2 * after_old, "the canvas does not show the new view"
        assert before_new > 0.5 and before_new > 2 * before_old, "the first screenshot does not show the first view"
        assert change > 1.0, "the page did not change after the drag"

        # 4b. second keyframe and save
        button(driver, "Add keyframe").click()
        wait_for(lambda: len(viewer.editor.path.keyframes) == 2, timeout, "the second keyframe")
        button(driver, "Save camera path").click()
        saved = wait_for(lambda: (out_dir / "camera_paths" / "path.json").is_file() and out_dir / "camera_paths" / "path.json",
                         timeout, "the saved camera path")
        cams, fps = load_camera_path(saved, scene.rig())
        poses = cams.c2w.double().numpy()
        err = max(np.abs(poses[0] - first.view.c2w).max(), np.abs(poses[-1] - second.view.c2w).max())
        log.append(f"saved {saved.name}: {len(cams)} frames at {fps:g} fps; keyframe poses agree to {err:.1e}")
        assert len(cams) == round(2.0 * fps) + 1 and err < 1e-3, "the saved path is not the two keyframes"

        # 5. resume
        button(driver, "Resume training").click()
        resumed = trainer.step
        wait_for(lambda: trainer.step > resumed + 3, timeout, "training to resume")
        log.append(f"resumed: step {resumed} -> {trainer.step}")
        errors = [e for e in (driver.get_log("browser") or []) if e.get("level") == "SEVERE"]
        assert not errors, f"the page logged errors: {errors[:3]}"
    except AssertionError as exc:  # what was measured up to the failure, to read in a CI log
        raise AssertionError("\n".join([str(exc), *log])) from None
    finally:
        trainer.config.steps = trainer.step  # ends the training loop at its next check
        trainer.pause.clear()
        training.join(timeout=60)
        if driver is not None:
            driver.quit()
        viewer.stop()
        scratch.cleanup()
    return log


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", nargs="?", type=Path, help="trained radiance run directory")
    parser.add_argument("--synthetic", action="store_true", help="train a tiny NeRF on a synthetic scene first")
    parser.add_argument("--timeout", type=float, default=90.0, help="seconds to wait for each step")
    parser.add_argument("--shots", type=Path, help="save the screenshots and frames compared into this folder")
    args = parser.parse_args(argv)
    if (args.run is None) == (not args.synthetic):
        parser.error("give a RUN directory or --synthetic")
    with tempfile.TemporaryDirectory(prefix="ngp-viewer-run-") as tmp:
        run_dir = tiny_run(Path(tmp)) if args.synthetic else args.run
        try:
            if args.shots is not None:
                args.shots.mkdir(parents=True, exist_ok=True)
            lines = check(run_dir, args.timeout, args.shots)
        except AssertionError as exc:
            print(f"FAILED: {exc}")
            return 1
    for line in lines:
        print(line)
    print("viewer browser check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
