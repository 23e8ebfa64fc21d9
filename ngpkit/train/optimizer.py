"""The optimizer of a run: Adam over the task's parameter groups (the config's `optim` section),
each group's learning rate its scale of the base rate times the task's schedule factor."""

from __future__ import annotations

import torch

from ngpkit.tasks.config import Optim
from ngpkit.tasks.protocol import Task
from ngpkit.train.lazy_adam import LazyAdam


def build_optimizer(task: Task, optim: Optim) -> torch.optim.Adam:
    """Adam over `task.param_groups()`; a group's `lr_scale` (default 1) scales the base rate."""
    groups = task.param_groups()
    for g in groups:
        g.setdefault("weight_decay", 0.0)
        g["base_lr"] = optim.lr * g.pop("lr_scale", 1.0)
        g["lr"] = g["base_lr"]
        g["params"] = list(g["params"])
    # fused=True: one pass over each parameter instead of several (≈7× faster on a 5M-entry
    # hash table on the 2-core CPU); same math and state_dict as the default implementation.
    fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for g in groups for p in g["params"])
    # groups marked lazy (the hash tables with optim.lazy_tables) update only their touched entries
    adam = LazyAdam if any(g.get("lazy") for g in groups) else torch.optim.Adam
    return adam(groups, lr=optim.lr, betas=tuple(optim.betas), eps=optim.eps, fused=fused)


def set_learning_rate(optimizer: torch.optim.Optimizer, base_lr: float, factor: float) -> float:
    """Every group at its base rate times `factor`; returns the run's base rate times `factor`."""
    for g in optimizer.param_groups:
        g["lr"] = g["base_lr"] * factor
    return base_lr * factor


def parameters(optimizer: torch.optim.Optimizer) -> list[torch.nn.Parameter]:
    """The optimizer's parameters, group by group."""
    return [p for g in optimizer.param_groups for p in g["params"]]
