"""Where the time of an Instant-NGP training step goes (`ngp bench ngp DATA --profile`).

Runs training steps of a task under torch.profiler with a named range around each stage of the
loop (the task's own ranges mark its stages inside `train_step`: sampling rays, marching, the
density pass, rendering, the loss) and reports milliseconds per step per stage, plus the custom
kernels (hash encoding, fused MLP, compositing) forward and backward, and the rest as Python and
framework overhead.
"""

from __future__ import annotations

import time

import torch
from torch.profiler import ProfilerActivity, profile, record_function

# Names of the ranges the loop below and NgpTask.train_step open, in step order.
LOOP_STAGES = ("zero grad", "train step", "backward", "optimizer", "occupancy update")
TASK_STAGES = ("sample rays", "march", "density pass", "targets", "render", "loss")
# The native kernels' autograd functions, as the profiler names them (their backward ends in "Backward").
KERNELS = {"hash encoding": "_HashEncodeNative", "fused MLP": "_FusedMLPFunction", "compositing": "_CompositeNative"}


def _step(task, optimizer, step: int, generator: torch.Generator) -> None:
    with record_function("zero grad"):
        optimizer.zero_grad(set_to_none=True)
    with record_function("train step"):
        out = task.train_step(step, generator)
    with record_function("backward"):
        if not out.backward_done:
            out.loss.backward()
    with record_function("optimizer"):
        optimizer.step()
    with record_function("occupancy update"):
        task.after_step(step + 1, generator)


def profile_steps(task, optimizer, start_step: int, steps: int = 20, warmup: int = 3, seed: int = 0) -> dict:
    """Milliseconds per step of each stage over `steps` steps (after `warmup` unprofiled ones)."""
    generator = torch.Generator().manual_seed(seed)
    for k in range(warmup):
        _step(task, optimizer, start_step + k, generator)
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for k in range(steps):
            _step(task, optimizer, start_step + warmup + k, generator)
    wall = (time.perf_counter() - t0) * 1000.0 / steps
    totals: dict[str, float] = {}
    kernels = {name: {"forward": 0.0, "backward": 0.0} for name in KERNELS}
    for event in prof.key_averages():
        ms = event.cpu_time_total / 1000.0 / steps
        if event.key in LOOP_STAGES or event.key in TASK_STAGES:
            totals[event.key] = totals.get(event.key, 0.0) + ms
        for name, marker in KERNELS.items():
            if event.key in (marker, marker + "Backward"):
                kernels[name]["backward" if event.key.endswith("Backward") else "forward"] += ms
    stages = {name: round(totals.get(name, 0.0), 2) for name in LOOP_STAGES}
    inside = {name: round(totals.get(name, 0.0), 2) for name in TASK_STAGES}
    accounted = sum(stages.values())
    return {"ms_per_step": round(wall, 2), "stages": stages, "train_step_stages": inside,
            "kernels_ms": {k: {d: round(v, 2) for d, v in dv.items()} for k, dv in kernels.items()},
            "outside_the_stages_ms": round(max(wall - accounted, 0.0), 2), "steps": steps,
            "rays_per_step": task.n_rays}


def format_profile(result: dict) -> str:
    lines = [f"one training step: {result['ms_per_step']:.1f} ms ({result['rays_per_step']} rays)"]
    for name, ms in result["stages"].items():
        lines.append(f"  {name:<18} {ms:8.1f} ms")
        if name == "train step":
            for inner, inner_ms in result["train_step_stages"].items():
                lines.append(f"    {inner:<16} {inner_ms:8.1f} ms")
    lines.append(f"  {'(loop overhead)':<18} {result['outside_the_stages_ms']:8.1f} ms")
    lines.append("  kernels (inside the stages above):")
    for name, dv in result["kernels_ms"].items():
        lines.append(f"    {name:<16} forward {dv['forward']:7.1f} ms, backward {dv['backward']:7.1f} ms")
    return "\n".join(lines)
