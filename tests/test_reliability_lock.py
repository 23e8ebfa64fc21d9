"""One writer per run directory (issue 31, items 1 and 2): two trainers started at once on one run
are refused but one, which logs every step once; a writer that finds the run locked exits with
one line naming the owner's pid and host; a dead owner's lock is taken over with a warning; a new
run never lands on an existing one, and --force moves the old one aside, never deleting it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_run import TINY_NERF, make_tiny_run

from ngpkit import cli, runlock
from ngpkit.data.synthetic import generate
from ngpkit.errors import RunError
from ngpkit.runio import CHECKPOINT

HOST = socket.gethostname()
# A trainer that waits for each command line on stdin, runs it as `ngp` would and answers one JSON
# line; the test sends both trainers each command at the same instant (the torch import is paid
# once). So that the two attempts on the lock overlap however the CPU is shared (a trainer starved
# of it could otherwise start only after the other has finished), each trainer marks its first
# attempt of a command in FOLDER, and one that got the lock waits for the other's mark.
DRIVER = """
import contextlib, io, json, os, sys, time
from pathlib import Path
import torch  # noqa: F401
import ngpkit.runlock as runlock
from ngpkit.cli import main
import ngpkit.commands.train, ngpkit.runs, ngpkit.report  # noqa: F401

folder, real_acquire, state = Path(sys.argv[1]), runlock.acquire, {"command": -1, "armed": False}

def acquire(run_dir, command):
    first, state["armed"] = state["armed"], False
    try:
        return real_acquire(run_dir, command)
    finally:
        if first:
            (folder / f"{state['command']}-{os.getpid()}").touch()
            deadline = time.monotonic() + 60
            while len(list(folder.glob(f"{state['command']}-*"))) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)

runlock.acquire = acquire
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    state["command"] += 1
    state["armed"] = True
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(json.loads(line))
    print(json.dumps({"code": code, "out": out.getvalue(), "err": err.getvalue()}), flush=True)
"""
# A process holding a run's lock until its stdin closes (or it is killed).
HOLDER = """
import sys
from ngpkit import runlock
runlock.acquire(sys.argv[1], "ngp test")
print("held", flush=True)
sys.stdin.read()
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("lock") / "scene", res=16, views=8)


def tiny(steps: int) -> list[str]:
    sets = [x for k, v in {**TINY_NERF, "loop.val_views": 1}.items() for x in ("--set", f"{k}={v}")]
    return ["--steps", str(steps), "--no-progress", "--set", "tensorboard=false", "--set", "val_every=0",
            "--set", "log_every=1", "--set", "checkpoint_every=0", *sets]


def train_steps(run: Path) -> list[int]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r["step"] for r in map(json.loads, lines) if r.get("kind") == "train"]


def test_two_trainers_at_once_one_proceeds_the_other_names_the_owner(scene, tmp_path):
    run = tmp_path / "run"
    marks = tmp_path / "attempts"
    marks.mkdir()
    trainers = [subprocess.Popen([sys.executable, "-c", DRIVER, str(marks)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        assert all(json.loads(p.stdout.readline()) == {"ready": True} for p in trainers)
        for i in range(10):
            steps = 5 * (i + 1)
            argv = (["train", str(scene), "--method", "nerf", "--out", str(run), *tiny(steps)] if i == 0
                    else ["train", "--resume", str(run), "--steps", str(steps), "--no-progress"])
            for p in trainers:  # both at once: one write each, no output read in between
                p.stdin.write(json.dumps(argv) + "\n")
                p.stdin.flush()
            results = [json.loads(p.stdout.readline()) for p in trainers]
            codes = [r["code"] for r in results]
            assert sorted(codes) == [0, 2], (i, results)
            winner, loser = trainers[codes.index(0)], results[codes.index(2)]
            assert f"done: step={steps}" in results[codes.index(0)]["out"], results
            assert loser["err"].count("\n") == 1 and "Traceback" not in loser["err"], loser
            assert f"in use by pid {winner.pid} on host {HOST}" in loser["err"], (loser, winner.pid)
            assert train_steps(run) == list(range(1, steps + 1))  # every step logged once
    finally:
        for p in trainers:
            p.stdin.close()
            p.wait(timeout=60)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("lock-run"), steps=6, res=16, views=6)


def test_a_locked_run_refuses_writers_and_a_dead_owners_lock_is_taken_over(trained, tmp_path, capsys):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(trained)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(RunError, match=f"in use by pid {holder.pid} on host {HOST} \\(ngp test, since "):
            runlock.acquire(trained, "ngp train")
        capsys.readouterr()
        for argv in (["eval", str(trained), "--no-lpips"], ["render", str(trained), "--views", "0"],
                     ["train", "--resume", str(trained), "--steps", "9"],
                     ["export", "pointcloud", str(trained), "--out", str(trained / "points.ply")]):
            assert cli.main(argv) == 2, argv
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"pid {holder.pid} on host {HOST}" in err, (argv, err)
        outside = tmp_path / "renders"  # writing elsewhere only reads the run: no lock needed
        assert cli.main(["render", str(trained), "--views", "0", "--outputs", "rgb", "--out", str(outside),
                         "--no-progress"]) == 0
        assert len(list(outside.glob("*.png"))) == 1
        holder.kill()  # SIGKILL: the owner never releases; the kernel drops its flock
        holder.wait(timeout=30)
        assert holder.returncode == -signal.SIGKILL
        with runlock.acquire(trained, "ngp train"):
            warning = capsys.readouterr().err
            assert f"taking over the lock left by pid {holder.pid} on host {HOST}" in warning
            assert json.loads((trained / runlock.LOCK_FILE).read_text())["pid"] == os.getpid()
        assert (trained / runlock.LOCK_FILE).read_text() == ""  # released cleanly: nothing to take over
        with runlock.acquire(trained, "ngp train"):
            assert capsys.readouterr().err == ""
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(timeout=30)


def test_the_lock_is_reentrant_and_a_command_keeps_it_to_its_end(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    outer = runlock.acquire(run, "ngp train")
    inner = runlock.acquire(run, "ngp report")  # the same process again: no refusal
    inner.release()
    assert runlock.holds(run)
    outer.release()
    outer.release()  # twice is once
    assert not runlock.holds(run)
    with runlock.command_scope():
        runlock.acquire(run, "ngp train").release()
        assert runlock.holds(run)  # released by the code, kept until the command ends
    assert not runlock.holds(run)


def test_out_onto_an_existing_run_refuses_and_force_moves_it_aside(scene, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["train", str(scene), "--method", "nerf", "--out", str(run), *tiny(4)]) == 0
    before = {name: (run / name).read_bytes() for name in (CHECKPOINT, "metrics.jsonl", "metrics.json")}
    capsys.readouterr()
    assert cli.main(["train", str(scene), "--method", "nerf", "--out", str(run), *tiny(2)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{run}: holds a run; --resume {run} continues it, --force moves it aside" in err
    assert {name: (run / name).read_bytes() for name in before} == before  # untouched

    assert cli.main(["train", str(scene), "--method", "nerf", "--out", str(run), "--force", *tiny(2)]) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(aside) == 1 and f"moved the previous {run} aside to {aside[0]} (nothing deleted)" in capsys.readouterr().out
    assert {name: (aside[0] / name).read_bytes() for name in before} == before  # the old run, whole
    assert train_steps(run) == [1, 2]  # the new run's log alone

    with pytest.raises(RunError, match="holds the input"):  # --force never moves the dataset aside
        from ngpkit.runs.claim import claim_new_run

        claim_new_run(scene.parent, [scene], force=True)
    assert scene.is_dir()



def test_force_locks_the_new_run_directory_for_its_whole_life(tmp_path):
    """--force moves the old run aside and holds the lock of the new folder at RUN, so a second
    `--out RUN --force` started meanwhile is refused (it once locked only the moved-aside folder's
    lock file, and both trainers wrote into RUN)."""
    from ngpkit.runs.claim import claim_new_run

    run = tmp_path / "run"
    run.mkdir()
    (run / "old.txt").write_text("the previous run")
    claim = claim_new_run(run, [], force=True)
    try:
        probe = subprocess.run([sys.executable, "-c", "import sys\nfrom ngpkit import runlock\n"
                                "runlock.acquire(sys.argv[1], 'ngp test')", str(run)], capture_output=True, text=True)
        assert probe.returncode != 0 and f"in use by pid {os.getpid()} on host {HOST}" in probe.stderr, probe.stderr
        assert (claim.aside / "old.txt").read_text() == "the previous run" and list(run.iterdir()) == [run / ".lock"]
        assert not list(tmp_path.glob(".run.claiming-*"))
        free = subprocess.run([sys.executable, "-c", "import sys\nfrom ngpkit import runlock\n"
                               "runlock.acquire(sys.argv[1], 'ngp test')", str(claim.aside)], capture_output=True, text=True)
        assert free.returncode == 0, free.stderr  # the old folder's lock was let go
    finally:
        claim.lock.release()
