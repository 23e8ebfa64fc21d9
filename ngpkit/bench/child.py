"""What the benchmarks that measure in a child process share: run the child (so its peak RSS is
its own) and read the JSON line it prints last; print and save the results."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path


def run_json_child(cmd: list[str], what: str) -> dict:
    """Run `cmd` and return the JSON object on its last stdout line; SystemExit with its stderr's tail on failure."""
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{what} failed ({' '.join(cmd)}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def report(results: dict, json_path: Path | None) -> None:
    """Print `results` as JSON and, when asked, write them to `json_path` (atomically)."""
    print(json.dumps(results, indent=2))
    if json_path:
        from ngpkit.runio import write_json

        write_json(json_path, results)
