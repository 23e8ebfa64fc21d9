"""Data-parallel training on torch.distributed (gloo, 2 processes on the CPU): 2 workers with half
the batch each reach the same parameters as 1 process with the whole batch (NeRF and
Instant-NGP, occupancy-grid updates and the adaptive ray count included), sharded evaluation and
rendering write what one process writes, and a killed worker makes the others stop with one
clear line instead of hanging."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from polling import until
from tiny_run import TINY_NERF, build_task, make_tiny_run, trainer

from ngpkit import distributed
from ngpkit.data.synthetic import generate
from ngpkit.runio import load_checkpoint

TINY_FIELD = {"n_levels": 8, "log2_T": 14, "model.n_max": 256, "target_samples": 1 << 12, "val_views": 2,
              "precision": "fp32"}
TINY_NGP = {**TINY_FIELD, "sampler": "grid", "sampler.resolution": 32, "sampler.warmup": 8, "sampler.update_every": 4}
# NeRF draws its stratified offsets and density noise per worker (each from its own stream), so
# the equivalence is checked with both off; an odd ray count gives the workers unequal shares.
NERF_EXACT = {**TINY_NERF, "sampler.rays": 63, "sampler.perturb": False, "sampler.raw_noise_std": 0.0,
              "optim.lr": 5e-3}
# Proposal sampling jitters every ray's partitions after the batch split; an odd ray count gives
# the workers unequal shares.
TINY_PROPOSAL = {**TINY_FIELD, "sampler": "proposal", "sampler.samples": (16, 8), "sampler.field_samples": 8,
                 "initial_rays": 63, "min_rays": 63, "max_rays": 63}
STEPS = 12


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("dist") / "scene", res=24, views=8)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker_env(rank: int, world: int, port: int) -> dict[str, str]:
    return {"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank), "LOCAL_WORLD_SIZE": str(world),
            "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), NGP_TIMEOUT: "60"}


NGP_TIMEOUT = distributed.TIMEOUT_ENV


def _weights(task) -> dict[str, torch.Tensor]:
    """Every trained weight of the task (NeRF's coarse and fine networks, Instant-NGP's field)."""
    state = task.state_dict()
    nets = [n for n in ("field", "coarse", "fine", "proposal") if isinstance(state.get(n), dict)]
    return {f"{n}.{k}": v.detach().clone() for n in nets for k, v in state[n].items()}


def _train(method: str, data: Path, overrides: dict, run_dir: Path,
           comm: distributed.Comm | None = None) -> dict[str, torch.Tensor]:
    task, _ = build_task(method, data, comm, **overrides)
    trainer(task, run_dir, STEPS, comm).fit()
    return _weights(task)


def _spawned(rank: int, world: int, port: int, method: str, data: str, overrides: dict, out: str) -> None:
    os.environ.update(_worker_env(rank, world, port))
    comm = distributed.init_from_env("cpu")  # handed to the task and the Trainer: nothing reads it from a global
    torch.save(_train(method, Path(data), overrides, Path(out) / "run", comm), Path(out) / f"rank{rank}.pt")
    # leave as the CLI's workers do (a barrier, the group torn down, no interpreter teardown): a
    # worker that returned into the interpreter's exit was once aborted there in CI ("terminate
    # called without an active exception", SIGABRT) after its work was saved
    distributed.shutdown(0)


def _two_workers(tmp_path: Path, method: str, data: Path, overrides: dict) -> list[dict[str, torch.Tensor]]:
    mp.spawn(_spawned, args=(2, _free_port(), method, str(data), overrides, str(tmp_path)), nprocs=2, join=True)
    return [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]


# Adam with eps 1e-15 turns rounding-level gradient differences (the workers' gradients are summed
# in another order) on hash entries whose gradient is nearly zero into steps of about the learning
# rate: measured 12 of 234,082 entries beyond 1e-4 after 12 steps, all MLP weights within 3e-5.
_ADAM_STRAYS = {"field.encoding.table": (1e-4, 1e-2)}  # (fraction of entries, their bound)


def _assert_same(one: dict, two: dict, initial: dict, atol: float, stray: dict | None = None) -> None:
    moved = max(float((one[k] - initial[k]).abs().max()) for k in one)
    assert moved > 100 * atol, moved  # training changed the weights far beyond the tolerance
    _assert_close(one, two, atol, stray)


def _assert_close(one: dict, two: dict, atol: float, stray: dict | None = None) -> None:
    for k in one:
        diff = (two[k] - one[k]).abs()
        if stray and k in stray:
            fraction, bound = stray[k]
            assert float((diff > atol).float().mean()) <= fraction and float(diff.max()) <= bound, \
                (k, int((diff > atol).sum()), float(diff.max()))
        else:
            assert float(diff.max()) <= atol, (k, float(diff.max()))


def _initial(method: str, data: Path, overrides: dict) -> dict:
    return _weights(build_task(method, data, **overrides)[0])


def test_two_ngp_workers_with_half_the_batch_match_one_process(scene_dir, tmp_path):
    one = _train("ngp", scene_dir, TINY_NGP, tmp_path / "one")
    ranks = _two_workers(tmp_path, "ngp", scene_dir, TINY_NGP)
    _assert_same(one, ranks[0], _initial("ngp", scene_dir, TINY_NGP), atol=1e-4, stray=_ADAM_STRAYS)
    for k in one:  # the workers hold bit-identical weights
        assert torch.equal(ranks[0][k], ranks[1][k]), k
    # rank 0 alone wrote the run; the grid updates of steps 4, 8, 12 and the ray count took effect
    state = load_checkpoint(tmp_path / "run")
    reference = load_checkpoint(tmp_path / "one")
    assert state["task"]["n_rays"] == reference["task"]["n_rays"]
    assert torch.equal(state["task"]["grid"]["occupancy"], reference["task"]["grid"]["occupancy"])
    assert not bool(reference["task"]["grid"]["occupancy"].all())  # the grid did change


def test_two_ngp_workers_with_the_error_map_match_one_process(scene_dir, tmp_path):
    """Each worker deposits its share of the batch's losses; the windows' maps are summed over the
    workers, so both draw the global batch that one process draws."""
    overrides = {**TINY_NGP, "rays.error_map": True, "rays.error_map_window": 3}
    one = _train("ngp", scene_dir, overrides, tmp_path / "one")
    ranks = _two_workers(tmp_path, "ngp", scene_dir, overrides)
    _assert_same(one, ranks[0], _initial("ngp", scene_dir, overrides), atol=1e-4, stray=_ADAM_STRAYS)
    for k in one:
        assert torch.equal(ranks[0][k], ranks[1][k]), k
    state, reference = load_checkpoint(tmp_path / "run"), load_checkpoint(tmp_path / "one")
    assert reference["task"]["error_map"]["window"] > 3 * 1.5  # two windows ended: the map drew batches
    for key in ("pmf",):  # the drawn map (its cdf and density follow from it)
        assert torch.allclose(state["task"]["error_map"][key], reference["task"]["error_map"][key], rtol=1e-3), key


def test_two_ngp_workers_with_proposal_sampling_match_one_process(scene_dir, tmp_path):
    """Each worker draws the jitter of the global batch's partitions from the shared stream and
    keeps its rays': the stream stays in step on both, and every ray is sampled as in one process."""
    one = _train("ngp", scene_dir, TINY_PROPOSAL, tmp_path / "one")
    ranks = _two_workers(tmp_path, "ngp", scene_dir, TINY_PROPOSAL)
    assert any(k.startswith("proposal.") for k in one)  # the proposal networks are compared too
    _assert_same(one, ranks[0], _initial("ngp", scene_dir, TINY_PROPOSAL), atol=1e-4, stray=_ADAM_STRAYS)
    for k in one:
        assert torch.equal(ranks[0][k], ranks[1][k]), k


def test_two_nerf_workers_with_unequal_shares_match_one_process(scene_dir, tmp_path):
    one = _train("nerf", scene_dir, NERF_EXACT, tmp_path / "one")
    ranks = _two_workers(tmp_path, "nerf", scene_dir, NERF_EXACT)
    _assert_same(one, ranks[0], _initial("nerf", scene_dir, NERF_EXACT), atol=1e-5)
    for k in one:
        assert torch.equal(ranks[0][k], ranks[1][k]), k


def test_the_launcher_names_the_worker_that_failed_not_the_ones_it_stopped(tmp_path):
    """A worker that aborts (SIGABRT) or exits with an error is named, not rank 0 that the launcher
    then stopped with SIGTERM; among equals the lowest rank."""
    from torch.distributed.elastic.multiprocessing.errors import ProcessFailure

    from ngpkit.distributed import first_failure

    def failure(rank: int, exitcode: int) -> ProcessFailure:
        return ProcessFailure(local_rank=rank, pid=100 + rank, exitcode=exitcode, error_file=str(tmp_path / "none"))

    assert first_failure({0: failure(0, -15), 1: failure(1, -6)})[0] == 1
    assert first_failure({0: failure(0, -15), 1: failure(1, 2), 2: failure(2, -15)})[0] == 1
    assert first_failure({0: failure(0, 2), 1: failure(1, 2)})[0] == 0
    assert first_failure({0: failure(0, -15), 1: failure(1, -15)})[0] == 0


def test_shards_cover_the_batch_once():
    for world in (1, 2, 3, 5):
        parts = [distributed.Comm(rank=r, world=world).shard(17) for r in range(world)]
        covered = [i for p in parts for i in range(17)[p]]
        assert covered == list(range(17)), (world, parts)


def _cli(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ngpkit.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def _ngp_args(data: Path) -> list[str]:
    return [str(data), "--method", "ngp", *[f"--set={k}={json.dumps(v)}" for k, v in TINY_NGP.items()],
            "--val-every", "0", "--set=loop.tensorboard=false", "--set=loop.checkpoint_every=0"]


def test_resume_with_another_worker_count_continues_exactly(scene_dir, tmp_path):
    """6 steps in one process, resumed to 12 with 2 workers == 12 steps in one process."""
    from ngpkit.runs import start_session
    from ngpkit.tasks import build_config, get_method

    straight, split = tmp_path / "straight", tmp_path / "split"
    method = get_method("ngp")
    for run, steps in ((straight, 12), (split, 6)):
        config = build_config(method, overrides={**TINY_NGP, "data.path": str(scene_dir), "loop.steps": steps,
                                                 "loop.val_every": 0, "loop.tensorboard": False,
                                                 "loop.checkpoint_every": 0, "loop.progress": False})
        assert start_session(method, config, run).fit()
    resumed = _cli("train", "--resume", str(split), "--steps", "12", "--nproc", "2")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a, b = load_checkpoint(straight), load_checkpoint(split)
    assert a["step"] == b["step"] == 12
    _assert_close({f"field.{k}": v for k, v in a["task"]["field"].items()},
                  {f"field.{k}": v for k, v in b["task"]["field"].items()}, 1e-4, _ADAM_STRAYS)
    env = json.loads((split / "config.json").read_text())["environment"]
    assert env["world_size"] == 2 and env["threads_per_worker"] >= 1
    assert resumed.stdout.count("run: ") == 1  # rank 0 alone prints


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("dist-run"), steps=4, res=16, views=16)


def test_sharded_eval_scores_and_writes_what_one_process_does(tiny_run, tmp_path):
    run = tiny_run
    one = _cli("eval", str(run), "--no-lpips", "--json", "--out", str(tmp_path / "one"))
    two = _cli("eval", str(run), "--no-lpips", "--json", "--out", str(tmp_path / "two"), "--nproc", "2")
    assert one.returncode == 0 and two.returncode == 0, two.stderr[-2000:]
    a, b = json.loads(one.stdout), json.loads(two.stdout)
    assert [v["name"] for v in a["views"]] == [v["name"] for v in b["views"]] and len(a["views"]) >= 2
    assert a["mean"] == b["mean"] and a["views"] == b["views"]
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == sorted(p.name for p in (tmp_path / "two").iterdir())


def test_sharded_render_writes_what_one_process_writes(tiny_run, tmp_path):
    run = tiny_run
    render = _cli("render", str(run), "--split", "test", "--out", str(tmp_path / "r2"), "--nproc", "2",
                  "--no-progress")
    assert render.returncode == 0, render.stderr[-2000:]
    single = _cli("render", str(run), "--split", "test", "--out", str(tmp_path / "r1"), "--no-progress")
    assert single.returncode == 0
    names = sorted(p.name for p in (tmp_path / "r1").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "r2").iterdir()) and names
    from PIL import Image

    for name in names:
        assert np.array_equal(np.asarray(Image.open(tmp_path / "r1" / name)), np.asarray(Image.open(tmp_path / "r2" / name)))


def test_a_killed_worker_stops_the_other_with_one_clear_line(scene_dir, tmp_path):
    """Workers as torchrun starts them (the environment alone); rank 1 is killed mid-training."""
    port = _free_port()
    run = tmp_path / "run"
    args = [sys.executable, "-m", "ngpkit.cli", "train", *_ngp_args(scene_dir), "--steps", "100000", "--out", str(run),
            "--set=loop.log_every=1"]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, **_worker_env(r, 2, port)}) for r in range(2)]
    try:
        log = run / "metrics.jsonl"
        until(lambda: log.is_file() and len(log.read_text().splitlines()) >= 3, 60, "training to start",
              process=procs[0])
        procs[1].kill()
        _, err = procs[0].communicate(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert procs[0].returncode not in (0, None)
    last = err.strip().splitlines()[-1]
    assert last.startswith("ngp: error: rank 0 of 2:") and "another worker stopped" in last, err[-2000:]
    assert "Traceback" not in err


def test_nproc_refuses_what_it_cannot_do(scene_dir, tmp_path):
    image = tmp_path / "img.png"
    from PIL import Image

    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(image)
    out = _cli("image", "fit", str(image), "--nproc", "2", "--steps", "1")
    assert out.returncode == 2 and "data-parallel training is for radiance fields" in out.stderr
    out = _cli("train", str(scene_dir), "--nproc", "2", "--view")
    assert out.returncode == 2 and "--view" in out.stderr.splitlines()[-1]
    out = _cli("train", str(scene_dir), "--nproc", "0")
    assert out.returncode == 2 and "--nproc must be at least 1" in out.stderr
    out = _cli("eval", str(tmp_path), "--nproc", "2", env=_worker_env(0, 2, _free_port()))
    assert out.returncode == 2 and "under torchrun" in out.stderr
