"""What `ngp eval` writes (issue 31, items 3 and 7): never over the run's own files (`--out RUN`
is refused, RUN/metrics.json kept), and every evaluation records the step of the checkpoint it
scored, which evaluations.json and report.md show beside the run's later steps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tiny_run import make_tiny_run

from ngpkit import cli
from ngpkit.report import run_summary


@pytest.fixture()
def run(tmp_path) -> Path:
    return make_tiny_run(tmp_path, steps=6, res=16, views=6)


def test_eval_out_onto_a_run_is_refused_and_its_summary_kept(run, tmp_path, capsys):
    summary = (run / "metrics.json").read_bytes()
    other = make_tiny_run(tmp_path / "other", steps=2, res=16, views=6)
    for out in (run, other):
        capsys.readouterr()
        assert cli.main(["eval", str(run), "--out", str(out), "--no-lpips"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--out {out}: " in err and "training summary" in err, err
    assert (run / "metrics.json").read_bytes() == summary
    assert run_summary(run)["final"]["step"] == 6  # what `ngp runs` lists


def test_an_evaluation_records_the_step_it_scored(run, capsys):
    assert cli.main(["eval", str(run), "--no-lpips"]) == 0
    assert "scored the checkpoint of step 6" in capsys.readouterr().out
    (entry,) = json.loads((run / "evaluations.json").read_text()).values()
    assert entry["step"] == 6
    assert json.loads((run / "eval_test" / "metrics.json").read_text())["step"] == 6
    assert cli.main(["train", "--resume", str(run), "--steps", "9", "--no-progress"]) == 0  # trains on past it
    md = (run / "report.md").read_text()
    assert "| checkpoint step |" in md and "| 6 (the run is now at 9) |" in md, md
    assert cli.main(["eval", str(run), "--no-lpips"]) == 0
    assert "| 9 |" in (run / "report.md").read_text()
