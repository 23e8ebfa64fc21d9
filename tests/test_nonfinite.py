"""Steps with a NaN or infinite loss or gradient are skipped; too many in a row end training with
one clear error and a checkpoint of the last finite weights."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tiny_run import build_task, trainer

from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate
from ngpkit.nonfinite import NonFiniteGuard, TrainingDiverged
from ngpkit.runio import load_checkpoint

TINY = {"n_levels": 4, "log2_T": 12, "n_max": 64, "target_samples": 1 << 11, "sampler": "grid",
        "sampler.resolution": 16, "sampler.warmup": 8, "sampler.update_every": 4, "val_views": 1}


def test_trunc_exp_is_capped_and_its_gradient_clamped():
    """exp(x) up to 30, exp(30) above (an overflow to inf is impossible), the gradient exp(min(x, 15))."""
    from ngpkit.fields.ngp import TRUNC_EXP_GRAD_MAX, TRUNC_EXP_MAX, trunc_exp

    assert (TRUNC_EXP_MAX, TRUNC_EXP_GRAD_MAX) == (30.0, 15.0)
    x = torch.tensor([-3.0, 0.0, 14.0, 20.0, 40.0, 1e4], dtype=torch.float64, requires_grad=True)
    y = trunc_exp(x)
    torch.testing.assert_close(y.detach(), torch.exp(torch.tensor([-3.0, 0.0, 14.0, 20.0, 30.0, 30.0],
                                                                  dtype=torch.float64)), rtol=1e-12, atol=0)
    y.sum().backward()
    torch.testing.assert_close(x.grad, torch.exp(torch.tensor([-3.0, 0.0, 14.0, 15.0, 15.0, 15.0],
                                                              dtype=torch.float64)), rtol=1e-12, atol=0)
    assert torch.isfinite(trunc_exp(torch.tensor([1e30]))).all()


def test_the_guard_skips_nan_and_infinite_losses_and_gradients():
    guard = NonFiniteGuard(max_in_a_row=3)
    weight = torch.nn.Parameter(torch.zeros(4))
    weight.grad = torch.ones(4)
    assert guard.ok(1, torch.tensor(0.5), [weight])
    assert not guard.ok(2, torch.tensor(math.nan), [weight])
    weight.grad[2] = math.inf
    assert not guard.ok(3, torch.tensor(0.5), [weight])
    weight.grad[2] = 0.0
    assert guard.ok(4, torch.tensor(0.5), [weight])  # a finite step ends the run of skipped ones
    assert guard.skipped == 2 and guard.in_a_row == 0
    for step in (5, 6):
        assert not guard.ok(step, torch.tensor(math.inf), [weight])
    with pytest.raises(TrainingDiverged, match="not finite for 3 steps in a row from step 5"):
        guard.ok(7, torch.tensor(math.inf), [weight])


def test_a_diverging_run_stops_with_its_last_finite_weights(tmp_path):
    """The loss turns NaN from step 6 on: steps 6.. are skipped, the 20th in a row ends training
    with an error, and the checkpoint holds the weights after step 5 (all finite)."""
    scene = generate(tmp_path / "scene", res=16, views=6)
    task = build_task("ngp", scene, **TINY)[0]
    step_fn = task.train_step
    weights_after_5 = {}

    def diverging(step: int, generator: torch.Generator):
        out = step_fn(step, generator)
        if step == 5:
            weights_after_5.update({k: v.detach().clone() for k, v in task.field.state_dict().items()})
        if step >= 5:  # the 6th step (step index 5) onwards
            out.loss = out.loss * math.nan
        return out

    task.train_step = diverging
    fit = trainer(task, tmp_path / "run", 100, log_every=1)
    with pytest.raises(TrainingDiverged, match="from step 6"):
        fit.fit()
    state = load_checkpoint(tmp_path / "run")
    assert state["step"] == 24  # 5 finite steps, then 19 skipped ones, the 20th raised
    for name, saved in state["task"]["field"].items():
        assert torch.isfinite(saved).all(), name
        torch.testing.assert_close(saved, weights_after_5[name], rtol=0, atol=0)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = {r["step"]: r for r in records if r["kind"] == "train"}
    assert steps[24]["skipped_steps"] == 19 and "skipped_steps" not in steps[5]


def test_the_cli_reports_divergence_in_one_line(tmp_path, capsys, monkeypatch):
    scene = generate(tmp_path / "scene", res=16, views=6)
    from ngpkit.tasks import ngp as ngp_task

    step_fn = ngp_task.NgpTask.train_step

    def nan_step(self, step, generator):
        out = step_fn(self, step, generator)
        out.loss = out.loss * math.nan
        return out

    monkeypatch.setattr(ngp_task.NgpTask, "train_step", nan_step)
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
    code = ngp(["train", str(scene), "--method", "ngp", *sets, "--steps", "50", "--no-progress",
                "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and "ngp: error: training diverged" in err and "from step 1" in err and "Traceback" not in err
