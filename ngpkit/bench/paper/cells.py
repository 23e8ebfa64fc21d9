"""The cells of a paper claim's table and how they are run: each cell is one training run of a
method's full config, trained in a child process (`ngpkit.bench.paper.child`, so that its peak RSS
is its own) and stored as JSON under OUT/cells, keyed by everything that decides its figures. A
stored cell is not run again; one that was interrupted has no JSON and is run again from the
start. Progress is one line per cell as it starts and ends (and every 30 s while it runs, or a
live line in a terminal: `ngpkit.progress.phase`) and one line overall."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ngpkit.errors import NgpError
from ngpkit.progress import format_duration, phase, write_line
from ngpkit.runio import write_json

CELL_FORMAT = 1  # a change in what a cell records makes every stored cell stale


@dataclass
class Cell:
    """One training run of a claim: its method and whole config tree (`to_dict`), how it is
    trained (`schedule`: {"minutes": M} for one run to a time budget, {"ladder": [s, ...]} for
    validations at those training seconds) and scored (`evaluate`: the evaluation protocol's
    split and view step for radiance fields; {} for the task's own validation)."""

    claim: str
    name: str
    label: str
    method: str
    config: dict
    schedule: dict
    evaluate: dict = field(default_factory=dict)
    preset: str | None = None
    ablations: list[str] = field(default_factory=list)

    @property
    def key(self) -> str:
        """16 hex digits of the SHA-256 of everything that decides the cell's figures."""
        spec = {k: v for k, v in asdict(self).items() if k != "label"}
        text = json.dumps({"format": CELL_FORMAT, **spec}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def stem(self) -> str:
        return f"{self.claim}-{self.name}-{self.key}"

    def expected_seconds(self) -> float:
        """The training time the schedule asks for (for the overall estimate)."""
        if "ladder" in self.schedule:
            return float(max(self.schedule["ladder"]))
        return 60.0 * float(self.schedule["minutes"])


class CellStore:
    """Finished cells as OUT/cells/CLAIM-NAME-KEY.json; runs in progress in OUT/runs."""

    def __init__(self, out: Path):
        self.folder = Path(out) / "cells"
        self.runs = Path(out) / "runs"

    def path(self, cell: Cell) -> Path:
        return self.folder / f"{cell.stem}.json"

    def load(self, cell: Cell) -> dict | None:
        """The stored result of `cell`, or None when it has not finished."""
        path = self.path(cell)
        if not path.is_file():
            return None
        try:
            stored = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise NgpError(f"{path}: unreadable stored cell ({exc}); remove it to run the cell again") from None
        if not isinstance(stored, dict) or stored.get("key") != cell.key or not isinstance(stored.get("result"), dict):
            raise NgpError(f"{path}: not a stored cell of this bench (key or result missing); remove it to run the "
                           "cell again")
        return stored["result"]

    def save(self, cell: Cell, result: dict) -> None:
        write_json(self.path(cell), {"key": cell.key, "cell": asdict(cell), "result": result})


def run_child(cell: Cell, run_dir: Path, log: Path) -> dict:
    """Train and score `cell` in a child process; its result. The child's stderr goes to `log`
    (kept when it fails); a failure is one NgpError with the child's last line."""
    spec = {**asdict(cell), "run_dir": str(run_dir)}
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as err:
        child = subprocess.Popen([sys.executable, "-m", "ngpkit.bench.paper.child"], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            out, _ = child.communicate(json.dumps(spec))
        except BaseException:  # Ctrl-C, SIGTERM: the child stops too (training saves first)
            child.terminate()
            child.wait()
            raise
    if child.returncode != 0:
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        last = lines[-1] if lines else f"exit status {child.returncode}"
        if child.returncode == 130:
            raise KeyboardInterrupt
        raise NgpError(f"{cell.label}: {last.removeprefix('error: ')} (its log: {log})")
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        raise NgpError(f"{cell.label}: the child printed no result (its log: {log})") from None


def run_cells(cells: list[Cell], out: Path, summary, stream=None) -> list[dict]:
    """Every cell's result, running those not stored yet, in order, each in a child process;
    `summary(cell, result)` is a few words for its progress line (e.g. "27.31 dB")."""
    store = CellStore(out)
    stream = sys.stderr if stream is None else stream
    results: list[dict | None] = [store.load(c) for c in cells]
    total, stored = len(cells), sum(r is not None for r in results)
    claim = cells[0].claim if cells else ""
    write_line(f"{claim}: {total} cells, {stored} finished earlier (in {store.folder}), {total - stored} to run", stream)
    started, ran_expected = time.perf_counter(), 0.0
    for i, cell in enumerate(cells):
        tag = f"[{i + 1}/{total}] {cell.label}"
        if results[i] is not None:
            write_line(f"{tag}: finished earlier, not run again ({summary(cell, results[i])})", stream)
            continue
        run_dir, log = store.runs / cell.stem, store.runs / f"{cell.stem}.log"
        shutil.rmtree(run_dir, ignore_errors=True)  # what an interrupted attempt left
        t0 = time.perf_counter()
        with phase(tag, delay=0, stream=stream):
            result = run_child(cell, run_dir, log)
        result["cell_wall_seconds"] = round(time.perf_counter() - t0, 1)
        store.save(cell, result)
        shutil.rmtree(run_dir, ignore_errors=True)  # the checkpoints (up to GBs at large T); the figures are kept
        log.unlink(missing_ok=True)
        results[i] = result
        ran_expected += cell.expected_seconds()
        write_line(f"{tag}: {summary(cell, result)} ({format_duration(result['cell_wall_seconds'])})", stream)
        write_line(overall_line(cells, results, time.perf_counter() - started, ran_expected), stream)
    return results  # type: ignore[return-value]


def overall_line(cells: list[Cell], results: list[Any], elapsed: float, ran_expected: float) -> str:
    """'overall: 3/9 cells done, 9:30 this session, about 18:00 left' (the remaining cells'
    budgets, scaled by how much longer than their budgets the cells so far took)."""
    done = sum(r is not None for r in results)
    left = sum(c.expected_seconds() for c, r in zip(cells, results) if r is None)
    scale = elapsed / ran_expected if ran_expected > 0 else 1.0
    eta = f", about {format_duration(left * scale)} left" if done < len(cells) else ""
    return f"overall: {done}/{len(cells)} cells done, {format_duration(elapsed)} this session{eta}"


QUIET_LOOP = {"loop.progress": False, "loop.tensorboard": False, "loop.checkpoint_every": 0,
              "loop.checkpoint_minutes": 0.0}  # the parent prints the progress; the end's checkpoint is the only one


def make_cell(claim: str, name: str, label: str, method_name: str, schedule: dict, overrides: dict,
              evaluate: dict | None = None, preset: str | None = None, ablations: list[str] | None = None) -> Cell:
    """A cell of `method_name` with its config built as `ngp train` builds it (the preset, the
    ablations, then `overrides` and the quiet loop), checked now: a bad value is an NgpError
    before any cell runs."""
    from ngpkit.tasks import build_config, get_method
    from ngpkit.tasks.config import to_dict

    method = get_method(method_name)
    config = build_config(method, preset, list(ablations or []), {**overrides, **QUIET_LOOP})
    return Cell(claim, name, label, method_name, to_dict(config), schedule, dict(evaluate or {}), preset,
                list(ablations or []))
