"""Progress for terminals and for log files: the Trainer's bar and plain lines (reading the run's
time budget), phases, loops. Every clock here is a fake one: time moves only when a test says so."""

from __future__ import annotations

import io

import pytest
from tiny_run import TINY_NERF

from ngpkit import progress
from ngpkit.cli import main
from ngpkit.clock import RunClock, TimeBudget
from ngpkit.data.synthetic import generate
from ngpkit.progress import TrainProgress, bar, phase


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def budget(max_minutes: float | None = None) -> tuple[TimeBudget, FakeClock]:
    clock = FakeClock()
    return TimeBudget(max_minutes, RunClock(source=clock)), clock


class ManualTicker:
    """phase()'s ticker for tests: nothing runs by itself; the test calls `tick` (one check)."""

    def __init__(self, interval: float, tick) -> None:
        self.interval, self.tick = interval, tick

    def stop(self) -> None:
        pass


def manual(tickers: list):
    """A ticker factory that keeps what it made in `tickers`."""
    def make(interval, tick):
        tickers.append(ManualTicker(interval, tick))
        return tickers[-1]
    return make


RECORD = {"kind": "train", "step": 1, "loss": 0.0123, "rays_per_s": 12345.6, "psnr": 24.317}


def test_plain_lines_when_not_a_terminal():
    log = io.StringIO()
    history: list[dict] = []
    limits, clock = budget()
    progress = TrainProgress(100, 0, True, limits, log_seconds=0.0, history=history, stream=log)
    progress.logged(RECORD)
    clock.now = 1.5
    progress.stepped(0.01)
    history.append({"kind": "val", "step": 1, "psnr": 21.5, "split": "val"})  # the Trainer appends as it validates
    clock.now = 3.0
    progress.stepped(0.02)
    progress.close()
    text = log.getvalue()
    assert "\r" not in text
    first, second = text.splitlines()
    assert first == ("step 1/100 | 0:01 elapsed | loss 0.0123 | batch PSNR 24.32 | 12,346 rays/s | "
                     "1% of budget, eta 2:28")
    assert second.startswith("step 2/100 | 0:03 elapsed |") and "val PSNR 21.50 (val, step 1)" in second


def test_plain_lines_say_what_the_march_keeps():
    log = io.StringIO()
    progress = TrainProgress(100, 0, True, budget()[0], log_seconds=0.0, history=[], stream=log)
    progress.logged({**RECORD, "samples_per_ray": 5.46, "marched_per_ray": 30.7, "occupied": [0.081, 0.5]})
    progress.stepped(0.01)
    progress.close()
    assert "| 5.5 samples/ray of 31 marched, grid 8%/50% occupied |" in log.getvalue()


def test_lines_every_log_seconds_and_the_time_budget():
    log = io.StringIO()
    limits, clock = budget(10.0)
    progress = TrainProgress(10**9, 0, True, limits, log_seconds=3600.0, stream=log)
    progress.logged(RECORD)
    for k in range(50):
        clock.now = 60.0 + k  # the run clock: loading, validation and training alike
        progress.stepped(limits.fraction())
    progress.close()
    lines = log.getvalue().splitlines()
    assert len(lines) == 2  # the first step, then the last one at close: the hour between lines never passed
    assert lines[0].startswith("step 1 | 1:00 of 10:00 | loss 0.0123 | batch PSNR 24.32")
    assert lines[1].startswith("step 50 | 1:49 of 10:00 |") and "18% of budget, eta 8:11" in lines[1]


def test_disabled_progress_says_nothing():
    log = io.StringIO()
    progress = TrainProgress(100, 0, False, budget()[0], stream=log)
    progress.logged(RECORD)
    progress.stepped(0.5)
    progress.close()
    assert log.getvalue() == ""


def test_terminal_bar_shows_budget_and_batch_psnr():
    tty = Terminal()
    limits, clock = budget(10.0)
    progress = TrainProgress(10**9, 0, True, limits, stream=tty)
    progress.logged(RECORD)
    clock.now = 150.0
    progress.stepped(limits.fraction())
    progress.close()
    shown = tty.getvalue().split("\r")[-1]
    assert "25%" in shown and "2:30 of 10:00" in shown and "batch PSNR 24.32" in shown and "eta 7:30" in shown
    assert "step 1 " in shown and "1000000000" not in shown  # the time budget, not the lifted step limit


def test_phase_in_a_log_announces_keeps_alive_and_times():
    log, clock, tickers = io.StringIO(), FakeClock(), []
    with phase("compiling things", total=4, count=lambda: 2, unit="files", every=0.05, delay=0.0, stream=log,
               clock=clock, ticker=manual(tickers)):
        for now in (0.02, 0.5, 1.1):  # the first check comes before `every` has passed: no line
            clock.now = now
            tickers[0].tick()
    assert log.getvalue().splitlines() == ["compiling things ...", "compiling things: 2/4 files, 0:00 so far",
                                           "compiling things: 2/4 files, 0:01 so far", "compiling things: done in 0:01"]
    log = io.StringIO()
    with pytest.raises(ValueError), phase("doomed", delay=0.0, stream=log, clock=clock, ticker=manual([])):
        raise ValueError("no")
    assert log.getvalue().splitlines() == ["doomed ...", "doomed: failed after 0:00"]


def test_quick_phases_stay_silent_long_ones_speak():
    log, clock, tickers = io.StringIO(), FakeClock(), []
    with pytest.raises(ValueError), phase("quick", delay=0.5, stream=log, clock=clock, ticker=manual(tickers)):
        clock.now = 0.4
        tickers[-1].tick()
        raise ValueError("an error says it all")
    with phase("quick too", delay=0.5, stream=log, clock=clock, ticker=manual(tickers)):
        clock.now += 0.4
        tickers[-1].tick()
    assert log.getvalue() == ""
    with phase("slower", delay=0.2, stream=log, clock=clock, ticker=manual(tickers)):
        clock.now += 0.5
        tickers[-1].tick()
    assert log.getvalue().splitlines() == ["slower ...", "slower: done in 0:00"]


def test_phase_in_a_terminal_is_a_live_line():
    tty = Terminal()
    with phase("validating at step 10", delay=0.0, stream=tty, clock=FakeClock(), ticker=manual([])):
        pass
    assert "validating at step 10 [00:00]" in tty.getvalue()


def test_bar_in_a_log_is_lines():
    log = io.StringIO()
    assert list(bar(range(3), desc="render", unit="view", every=0.0, stream=log)) == [0, 1, 2]
    assert log.getvalue().splitlines()[:3] == ["render: 1/3 view, 0:00", "render: 2/3 view, 0:00",
                                               "render: 3/3 view, 0:00"]


def test_ngp_train_in_a_log_prints_lines_and_says_what_it_does(tmp_path, capsys, monkeypatch):
    data = generate(tmp_path / "scene", res=24, views=8)
    monkeypatch.setattr(progress, "ANNOUNCE_AFTER", 0.0)  # every phase here is quick: announce them all
    sets = [arg for key, value in TINY_NERF.items() for arg in ("--set", f"{key}={value}")]
    assert main(["train", str(data), "--method", "nerf", *sets, "--steps", "6", "--val-every", "3", "--log-every", "0",
                 "--out", str(tmp_path / "logged")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert f"loading the scene's images from {data} ..." in lines
    assert "validating at step 3 ..." in lines and "validating at step 6 ..." in lines
    steps = [line for line in lines if line.startswith("step ")]
    assert [line.split()[1] for line in steps] == [f"{k}/6" for k in range(1, 7)]
    assert all("batch PSNR" in line and "rays/s" in line for line in steps)
    assert "val PSNR" in steps[-1] and "(val, step 3)" in steps[-1]


def test_log_every_is_a_train_option(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--method", "nerf", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--log-every FLOAT" in text and "(default: 30.0)" in text
