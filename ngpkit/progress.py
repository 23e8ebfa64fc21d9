"""What long work shows while it runs, in a terminal and in a log file alike.

In a terminal (stderr is a TTY) progress is a tqdm bar; otherwise (a file, a pipe, a cluster job)
it is one plain line every few seconds, never carriage-return updates that pile up into one huge
line. Three shapes:

- `phase(what)`: a stretch of work with no steps of its own (compiling, loading images,
  validating): announced when it starts, kept alive while it lasts, timed when it ends;
- `bar(iterable, desc)`: a loop over known items (rendering views or frames);
- `TrainProgress`: the Trainer's display: step, the run clock (of the `--max-minutes` budget),
  loss, the training-batch PSNR, rays/s, the last validation PSNR and the time left.

Everything goes to stderr, so a command's results (and its --json) on stdout stay clean.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TextIO

from ngpkit.clock import TimeBudget, TimeSource


def format_duration(seconds: float) -> str:
    left = int(seconds)
    return f"{left // 3600}:{left // 60 % 60:02d}:{left % 60:02d}" if left >= 3600 else f"{left // 60}:{left % 60:02d}"


def is_terminal(stream: TextIO | None = None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def write_line(text: str, stream: TextIO | None = None) -> None:
    """One line to `stream` (stderr), without breaking any tqdm bar that is showing."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr if stream is None else stream)
    with contextlib.suppress(AttributeError, ValueError):
        (sys.stderr if stream is None else stream).flush()


class _Ticker:
    """Calls `fn` every `interval` seconds from a daemon thread until stopped."""

    def __init__(self, interval: float, fn: Callable[[], None]):
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval, fn), daemon=True)
        self._thread.start()

    def _run(self, interval: float, fn: Callable[[], None]) -> None:
        while not self._stop.wait(interval):
            fn()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


ANNOUNCE_AFTER = 2.0  # seconds a phase runs before it is announced (quick ones stay silent)


@contextlib.contextmanager
def phase(what: str, total: int | None = None, count: Callable[[], int] | None = None, unit: str = "",
          every: float = 30.0, delay: float | None = None, stream: TextIO | None = None,
          clock: TimeSource = time.perf_counter, ticker: Callable[[float, Callable[[], None]], Any] | None = None
          ) -> Iterator[None]:
    """Say that `what` is being done once the body has run for `delay` seconds (default
    ANNOUNCE_AFTER; 0: at once). A terminal then shows a live line with the elapsed time (and
    `count()` of `total` when given); a log gets "what ...", a line every `every` seconds while it
    lasts, and "what: done in M:SS" (or "failed after") at the end. `clock` times it; `ticker(interval,
    tick)` (default a thread calling `tick` every `interval` seconds; it is stopped by `.stop()`)
    makes the checks while the body runs (tests give a fake clock and call `tick` themselves)."""
    stream = sys.stderr if stream is None else stream
    delay = ANNOUNCE_AFTER if delay is None else delay
    start = clock()
    terminal = is_terminal(stream)
    state: dict[str, Any] = {"announced": False, "live": None, "last": 0.0}
    lock = threading.Lock()

    def shown() -> str:
        return f"{count()}/{total} {unit}".rstrip() if count is not None and total else ""

    def tick() -> None:
        with lock:
            now = clock()
            if not state["announced"]:
                if now - start < delay:
                    return
                state["announced"], state["last"] = True, now
                if terminal:
                    from tqdm import tqdm

                    fmt = "{desc}: {n}/{total} " + unit + " [{elapsed}]" if total else "{desc} [{elapsed}]"
                    state["live"] = tqdm(total=total, desc=what, file=stream, leave=True, dynamic_ncols=True,
                                         bar_format=fmt, initial=count() if count is not None else 0)
                else:
                    write_line(f"{what} ...", stream)
            elif terminal:
                if count is not None:
                    state["live"].n = count()
                state["live"].refresh()
            elif now - state["last"] >= every:
                state["last"] = now
                progress = shown()
                write_line(f"{what}: {progress + ', ' if progress else ''}{format_duration(now - start)} so far",
                           stream)

    tick()
    ticker = (ticker or _Ticker)(min(0.5, every) if delay <= 0 else min(0.5, every, delay), tick)
    ok = False
    try:
        yield
        ok = True
    finally:
        ticker.stop()
        with lock:
            seconds = clock() - start
            if state["live"] is not None:
                if count is not None:
                    state["live"].n = count()
                state["live"].close()
            if state["announced"] and (not terminal or not ok):
                write_line(f"{what}: {'done in' if ok else 'failed after'} {format_duration(seconds)}", stream)


class _LineBar:
    """bar()'s log-file form: "desc: i/n unit, M:SS" at most every `every` seconds, and at the end.
    Like a tqdm bar, its count `n` may also be set directly and then `refresh()`ed, with a postfix
    (`set_postfix_str`) shown after the count."""

    def __init__(self, iterable: Iterable | None, total: int | None, desc: str, unit: str, every: float,
                 stream: TextIO):
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.every, self.stream = every, stream
        self.n, self.start, self.last = 0, time.perf_counter(), time.perf_counter()
        self.postfix = ""

    def _line(self) -> None:
        of = f"/{self.total}" if self.total is not None else ""
        postfix = f" ({self.postfix})" if self.postfix else ""
        write_line(f"{self.desc}: {self.n}{of} {self.unit}{postfix}, "
                   f"{format_duration(time.perf_counter() - self.start)}", self.stream)
        self.last = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.n += n
        self.refresh()

    def refresh(self) -> None:
        """A line when `every` seconds have passed since the last one."""
        if time.perf_counter() - self.last >= self.every:
            self._line()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text
        if refresh:
            self.refresh()

    def __iter__(self):
        for item in self.iterable or ():
            yield item
            self.update()
        self.close()

    def close(self) -> None:
        if self.n:
            self._line()
            self.n = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def bar(iterable: Iterable | None = None, total: int | None = None, desc: str = "", unit: str = "it",
        enabled: bool = True, every: float = 30.0, stream: TextIO | None = None) -> Any:
    """A tqdm bar in a terminal, plain lines every `every` seconds elsewhere, nothing when disabled."""
    stream = sys.stderr if stream is None else stream
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if not enabled:
        from tqdm import tqdm

        return tqdm(iterable, total=total, disable=True)
    if is_terminal(stream):
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, file=stream, dynamic_ncols=True)
    return _LineBar(iterable, total, desc, unit, every, stream)


class TrainProgress:
    """The Trainer's display of a run: step, the run clock (against the time budget when there is
    one), loss, training-batch PSNR, rays/s, the last validation PSNR (from `history`, the
    Trainer's validation list, read as it grows) and the time left in the whole budget (steps or
    minutes). A bar in a terminal (over the time budget when it has a limit, else over the steps);
    elsewhere a plain line every `log_seconds` of the budget's clock."""

    def __init__(self, total_steps: int, initial_step: int, enabled: bool, budget: TimeBudget,
                 log_seconds: float = 30.0, history: list[dict] | None = None, stream: TextIO | None = None):
        self.total_steps, self.step, self.budget = total_steps, initial_step, budget
        self.log_seconds = max(float(log_seconds), 0.0)
        self.history = history if history is not None else []
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.record: dict = {}
        self.budget_used = 0.0
        self.bar = None
        self.lines = enabled and not is_terminal(self.stream)
        self._last_line: float | None = None
        self._line_step = initial_step
        if enabled and not self.lines:
            from tqdm import tqdm

            timed = budget.limit is not None
            self.bar = tqdm(total=1000 if timed else total_steps, initial=0 if timed else initial_step,
                            dynamic_ncols=True, desc="train", file=self.stream,
                            bar_format="{desc} {percentage:3.0f}%|{bar}| {postfix}")

    # --- what the Trainer reports ---------------------------------------------------------------
    def logged(self, record: dict) -> None:
        """A metrics record was written (train kind: loss, rays_per_s, psnr, ...)."""
        self.record = record

    def stepped(self, budget_used: float | None = None) -> None:
        """One optimizer step is done (with the fraction of the whole budget used)."""
        self.step += 1
        if budget_used is not None:
            self.budget_used = budget_used
        if self.bar is not None:
            self.bar.set_postfix_str(self.status(), refresh=False)
            if self.budget.limit is not None:
                self.bar.update(int(self.budget_used * 1000) - self.bar.n)
            else:
                self.bar.update(1)
        elif self.lines:
            now = self.budget.clock.now()
            if self._last_line is None or now - self._last_line >= self.log_seconds:
                self._print_line(now)

    def _print_line(self, now: float) -> None:
        write_line(self.status(plain=True), self.stream)
        self._last_line, self._line_step = now, self.step

    def status(self, plain: bool = False) -> str:
        """The figures as one line: step, run clock, loss, batch PSNR, rays/s, last validation, ETA."""
        limit, elapsed = self.budget.limit, self.budget.elapsed()
        parts = [f"step {self.step:,}" + (f"/{self.total_steps:,}" if limit is None else "")]
        if limit is not None:
            parts.append(f"{format_duration(elapsed)} of {format_duration(limit)}")
        elif plain:
            parts.append(f"{format_duration(elapsed)} elapsed")
        r = self.record
        if "loss" in r:
            parts.append(f"loss {r['loss']:.4g}")
        if r.get("psnr") is not None:
            parts.append(f"batch PSNR {r['psnr']:.2f}")
        if "rays_per_s" in r:
            parts.append(f"{r['rays_per_s']:,.0f} rays/s")
        if plain and r.get("samples_per_ray") is not None:  # what the march keeps, in log lines only
            marched = f" of {r['marched_per_ray']:.0f} marched" if r.get("marched_per_ray") is not None else ""
            occupied = r.get("occupied")
            grid = f", grid {'/'.join(f'{v:.0%}' for v in occupied)} occupied" if occupied else ""
            parts.append(f"{r['samples_per_ray']:.1f} samples/ray{marched}{grid}")
        val = next((h for h in reversed(self.history) if h.get("psnr") is not None), None)
        if val is not None:
            parts.append(f"val PSNR {val['psnr']:.2f} ({val.get('split', 'val')}, step {val.get('step', '?')})")
        used = self.budget_used
        eta = "?" if used <= 0.0 or elapsed <= 0.0 else format_duration(elapsed * (1.0 - used) / used)
        parts.append(f"{used * 100:.0f}% of budget, eta {eta}" if plain else f"eta {eta}")
        return " | ".join(parts) if plain else " · ".join(parts)

    def note(self, text: str) -> None:
        """A message from the run (validation, checkpoint, interruption)."""
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(self.status(), refresh=False)
            self.bar.close()
            self.bar = None
        elif self.lines and self.step != self._line_step:
            self._print_line(self.budget.clock.now())
