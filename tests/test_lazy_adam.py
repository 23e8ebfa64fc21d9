"""Lazy Adam (`ngpkit.train.lazy_adam`): Adam's numbers on the entries a step's gradient touched,
nothing on the others, PyTorch's Adam on the dense groups, and Adam's state layout."""

from __future__ import annotations

import copy as copy_module

import pytest
import torch

from ngpkit.train.lazy_adam import LazyAdam

SETTINGS = {"lr": 1e-2, "betas": (0.9, 0.99), "eps": 1e-15}


def _pair(fused: bool):
    torch.manual_seed(0)
    table, mlp = torch.randn(64, 2), torch.randn(8, 5)
    ours = [torch.nn.Parameter(table.clone()), torch.nn.Parameter(mlp.clone())]
    theirs = [torch.nn.Parameter(table.clone()), torch.nn.Parameter(mlp.clone())]
    lazy = LazyAdam([{"params": [ours[0]], "lazy": True}, {"params": [ours[1]], "weight_decay": 1e-3}],
                    fused=fused, **SETTINGS)
    adam = torch.optim.Adam([{"params": [theirs[0]]}, {"params": [theirs[1]], "weight_decay": 1e-3}],
                            fused=fused, **SETTINGS)
    return ours, theirs, lazy, adam


@pytest.mark.parametrize("fused", [False, True])
def test_with_every_entry_touched_it_is_adam(fused):
    ours, theirs, lazy, adam = _pair(fused)
    for _ in range(5):
        grads = [torch.randn_like(p) for p in ours]  # no zero entries
        for params, opt in ((ours, lazy), (theirs, adam)):
            for p, g in zip(params, grads):
                p.grad = g.clone()
            opt.step()
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert set(lazy.state[ours[0]]) == set(adam.state[theirs[0]]) == {"step", "exp_avg", "exp_avg_sq"}


def test_untouched_entries_and_their_moments_stay_and_touched_ones_take_adams_step():
    ours, _, lazy, _ = _pair(False)
    table = ours[0]
    table.grad = torch.randn_like(table)
    lazy.step()  # every entry touched once: moments everywhere
    before = {k: v.clone() for k, v in lazy.state[table].items()}
    value = table.detach().clone()
    grad = torch.zeros_like(table)
    rows = torch.tensor([3, 17, 40])
    grad[rows] = torch.randn(3, 2)
    table.grad = grad
    lazy.step()
    untouched = torch.ones(64, dtype=torch.bool)
    untouched[rows] = False
    assert torch.equal(table.detach()[untouched], value[untouched])
    for key in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(lazy.state[table][key][untouched], before[key][untouched])
    # the closed form of Adam's second step on the touched rows
    b1, b2 = SETTINGS["betas"]
    m = b1 * before["exp_avg"][rows] + (1 - b1) * grad[rows]
    v = b2 * before["exp_avg_sq"][rows] + (1 - b2) * grad[rows] ** 2
    expected = value[rows] - SETTINGS["lr"] / (1 - b1**2) * m / ((v / (1 - b2**2)).sqrt() + SETTINGS["eps"])
    torch.testing.assert_close(table.detach()[rows], expected, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(lazy.state[table]["exp_avg"][rows], m)
    assert float(lazy.state[table]["step"]) == 2.0


def test_state_dict_round_trip_continues_identically():
    ours, _, lazy, _ = _pair(False)
    for _ in range(2):
        for p in ours:
            p.grad = torch.randn_like(p) * (torch.rand_like(p) < 0.5)
        lazy.step()
    copy = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    other = LazyAdam([{"params": [copy[0]], "lazy": True}, {"params": [copy[1]], "weight_decay": 1e-3}], **SETTINGS)
    other.load_state_dict(copy_module.deepcopy(lazy.state_dict()))  # as a checkpoint holds it (no aliasing)
    grads = [torch.randn_like(p) * (torch.rand_like(p) < 0.5) for p in ours]
    for params, opt in ((ours, lazy), (copy, other)):
        for p, g in zip(params, grads):
            p.grad = g.clone()
        opt.step()
    for a, b in zip(ours, copy):
        assert torch.equal(a, b)


def test_a_lazy_group_refuses_weight_decay():
    p = torch.nn.Parameter(torch.zeros(4))
    opt = LazyAdam([{"params": [p], "lazy": True, "weight_decay": 1e-3}], **SETTINGS)
    p.grad = torch.ones(4)
    with pytest.raises(ValueError, match="weight decay"):
        opt.step()
