"""The viewer's panel: render controls (output, resolution, preview), live training stats with
pause / resume, and `guarded`, which turns any error of a GUI callback into a message to the client
that caused it (and one log line) instead of a traceback.

Every value a client sends is checked again here: viser casts GUI values to the element's type
but does not enforce min / max or `disabled`, and a crafted client can send anything.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import threading
from collections.abc import Callable
from pathlib import Path

from ngpkit.viewer.camera import MAX_SIDE
from ngpkit.viewer.render import OUTPUTS
from ngpkit.viewer.worker import RenderWorker

log = logging.getLogger("ngpkit.viewer")
RESOLUTION_MIN = 32  # the smallest full frame the panel offers (previews may be smaller)


def notify(client, message: str, error: bool = True) -> None:
    """A notification on one client's page (nothing when the client is gone)."""
    if client is None:
        return
    try:
        client.add_notification(title="ngp viewer", body=message, color="red" if error else "green",
                                auto_close_seconds=8.0 if error else 12.0)
    except Exception as exc:
        log.warning("could not notify a client: %s", exc)


def guarded(fn: Callable) -> Callable:
    """Wrap a GUI callback: an exception becomes a notification to the event's client and a log line."""

    @functools.wraps(fn)
    def wrapper(event) -> None:
        try:
            fn(event)
        except Exception as exc:
            text = str(exc) or type(exc).__name__
            log.warning("%s: %s", fn.__name__.replace("_", " ").strip(), text)
            notify(getattr(event, "client", None), text)

    return wrapper


def as_number(value, lo: float, hi: float, name: str, whole: bool = False) -> float:
    """`value` as a finite number in [lo, hi] (ValueError naming `name` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a number")
    if whole and value != int(value):
        raise ValueError(f"{name} must be a whole number")
    if not lo <= value <= hi:
        raise ValueError(f"{name} must lie in {lo:g}..{hi:g}")
    return int(value) if whole else float(value)


def add_render_controls(server, worker: RenderWorker) -> dict:
    """Output (rgb / depth / opacity), the longer side of full frames and the preview scale."""
    gui = server.gui
    with gui.add_folder("Render"):
        output = gui.add_dropdown("Output", OUTPUTS, initial_value=worker.settings.output)
        side = gui.add_slider("Resolution", min=RESOLUTION_MIN, max=MAX_SIDE, step=16,
                              initial_value=worker.settings.max_side, hint="longer side of a still frame, pixels")
        preview = gui.add_slider("Preview scale", min=0.1, max=1.0, step=0.05, initial_value=worker.settings.preview_scale,
                                 hint="resolution while the camera moves, as a fraction of Resolution")

    @output.on_update
    @guarded
    def set_output(event) -> None:
        if output.value not in OUTPUTS:
            raise ValueError(f"output must be one of {', '.join(OUTPUTS)}")
        worker.update_settings(output=output.value)

    @side.on_update
    @guarded
    def set_resolution(event) -> None:
        worker.update_settings(max_side=as_number(side.value, RESOLUTION_MIN, MAX_SIDE, "resolution", whole=True))

    @preview.on_update
    @guarded
    def set_preview(event) -> None:
        worker.update_settings(preview_scale=as_number(preview.value, 0.05, 1.0, "preview scale"))

    return {"output": output, "resolution": side, "preview": preview}


def last_train_record(run_dir: Path | None, tail_bytes: int = 16384) -> dict:
    """The newest 'train' line of RUN/metrics.jsonl ({} when there is none)."""
    if run_dir is None:
        return {}
    path = Path(run_dir) / "metrics.jsonl"
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - tail_bytes))
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and record.get("kind") == "train":
            return record
    return {}


class TrainingPanel:
    """Live stats of a training run (step, time, rays/s, batch PSNR, last validation) and the
    pause / resume button; `trainer` is the running Trainer (its `pause` event is set here)."""

    def __init__(self, server, trainer, run_dir: Path | None, worker: RenderWorker, interval: float = 0.5):
        self.trainer, self.run_dir, self.worker = trainer, run_dir, worker
        self.pause = threading.Event()
        trainer.pause = self.pause
        self.finished: str | None = None  # "finished" / "interrupted" once fit() returned
        with server.gui.add_folder("Training"):
            self.stats = server.gui.add_markdown(self.text())
            self.button = server.gui.add_button("Pause training", icon=None, hint="pause / resume between two steps")
        self.button.on_click(guarded(self._toggle))
        self._stop = threading.Event()
        self._interval = interval
        self._thread = threading.Thread(target=self._tick, name="ngp-viewer-stats", daemon=True)
        self._thread.start()

    @property
    def paused(self) -> bool:
        return self.pause.is_set()

    def set_paused(self, paused: bool) -> None:
        if self.finished is not None:
            raise ValueError(f"training has {self.finished}")
        (self.pause.set if paused else self.pause.clear)()
        self.button.label = "Resume training" if paused else "Pause training"
        self.stats.content = self.text()

    def _toggle(self, event) -> None:
        self.set_paused(not self.paused)

    def done(self, how: str) -> None:
        """Training returned (`how`: finished / interrupted): the button goes, the stats stay."""
        self.finished = how
        self.pause.clear()
        self.button.visible = False
        self.stats.content = self.text()

    def text(self) -> str:
        t, cfg = self.trainer, self.trainer.config
        state = self.finished or ("paused" if self.pause.is_set() else "training")
        budget = f" · run clock {t.budget.elapsed() / 60.0:.1f} of {t.budget.max_minutes:g} min" \
            if t.budget.max_minutes else ""
        lines = [f"**{state}** · step {t.step:,} / {cfg.steps:,}", f"training time {t.train_seconds:.1f} s{budget}"]
        record = last_train_record(self.run_dir)
        if "rays_per_s" in record:
            lines.append(f"{record['rays_per_s']:,.0f} rays/s")
        if "psnr" in record:
            lines.append(f"batch PSNR {record['psnr']:.2f} dB (step {record.get('step', '?')})")
        vals = [h for h in t.history if "psnr" in h]
        if vals:
            lines.append(f"validation PSNR {vals[-1]['psnr']:.2f} dB (step {vals[-1]['step']})")
        frame = self.worker.last_frame
        if frame is not None:
            lines.append(f"last frame {frame.image.shape[1]}x{frame.image.shape[0]} in {frame.seconds * 1000:.0f} ms")
        return "  \n".join(lines)

    def _tick(self) -> None:
        shown = None
        while not self._stop.wait(self._interval):
            try:
                text = self.text()
                if text != shown:
                    self.stats.content = text
                    shown = text
            except Exception as exc:  # stats are best effort; never a traceback
                log.warning("training stats: %s", exc)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
