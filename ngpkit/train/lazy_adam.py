"""Adam that updates a hash table's entries only where this step's gradient touched them.

A training step reads a small share of a hash table's entries (those at the corners of its
samples' cells), yet dense Adam reads and writes every entry, its two moments and its gradient:
on a CPU the largest tables make that pass a sizeable part of a step. Lazy Adam (TensorFlow
Addons' LazyAdam, PyTorch's SparseAdam) updates the entries whose gradient is nonzero only: their
moments decay and take the gradient as Adam's do, with the bias correction of the parameter's step
count; the other entries, and their moments, stay as they are (dense Adam would keep moving them
by their decaying momentum). Groups marked ``lazy`` get this update; every other group gets
PyTorch's own Adam step, so the state (step, exp_avg, exp_avg_sq) and the state_dict have Adam's
layout either way.
"""

from __future__ import annotations

import math

import torch


class LazyAdam(torch.optim.Adam):
    """`torch.optim.Adam`, except that param groups with ``lazy=True`` update only the entries
    whose gradient is nonzero (no weight decay, amsgrad or maximize in those groups)."""

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        groups = self.param_groups
        dense = [g for g in groups if not g.get("lazy")]
        try:  # Adam's own step over the dense groups
            self.param_groups = dense
            if dense:
                super().step()
        finally:
            self.param_groups = groups
        for group in groups:
            if group.get("lazy"):
                self._lazy_step(group)
        return loss

    def _lazy_step(self, group: dict) -> None:
        if group.get("weight_decay", 0.0) or group.get("amsgrad") or group.get("maximize"):
            raise ValueError("LazyAdam: a lazy group takes no weight decay, amsgrad or maximize")
        beta1, beta2 = group["betas"]
        lr, eps = float(group["lr"]), float(group["eps"])
        for p in group["params"]:
            if p.grad is None:
                continue
            state = self.state[p]
            if not state:
                state["step"] = torch.tensor(0.0)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["step"] += 1
            t = float(state["step"])
            grad = p.grad.reshape(-1)
            touched = grad.nonzero().squeeze(1)
            if touched.numel() == 0:
                continue
            g = grad.index_select(0, touched)
            m_all, v_all, p_all = state["exp_avg"].view(-1), state["exp_avg_sq"].view(-1), p.view(-1)
            m = m_all.index_select(0, touched).mul_(beta1).add_(g, alpha=1.0 - beta1)
            v = v_all.index_select(0, touched).mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
            m_all.index_copy_(0, touched, m)
            v_all.index_copy_(0, touched, v)
            step_size = lr / (1.0 - beta1 ** t)
            denom = v.sqrt().div_(math.sqrt(1.0 - beta2 ** t)).add_(eps)
            p_all.index_add_(0, touched, m.div_(denom), alpha=-step_size)
