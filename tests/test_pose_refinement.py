"""Per-image pose refinement (`ngpkit.cameras.refinement`): the exponential map against closed
forms, zero corrections as the identity, gradients at zero, and corrections that undo a known pose
error by gradient descent on rays alone."""

from __future__ import annotations

import math

import torch

from ngpkit.cameras.refinement import PoseRefinement, skew, so3_exp


def test_so3_exp_matches_closed_forms_and_the_matrix_exponential():
    angle = 0.7
    rz = so3_exp(torch.tensor([0.0, 0.0, angle], dtype=torch.float64))
    c, s = math.cos(angle), math.sin(angle)
    assert torch.allclose(rz, torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64))
    gen = torch.Generator().manual_seed(3)
    w = torch.randn(64, 3, generator=gen, dtype=torch.float64) * torch.rand(64, 1, generator=gen, dtype=torch.float64)
    w[:4] *= 1e-6  # the small-angle branch
    r = so3_exp(w)
    assert torch.allclose(r, torch.linalg.matrix_exp(skew(w)), atol=1e-12)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(64, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(64, dtype=torch.float64))


def test_so3_exp_gradient_is_finite_and_correct_at_zero():
    w = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(so3_exp, (w,))
    w = (torch.randn(5, 3, dtype=torch.float64) * 0.5).requires_grad_()
    assert torch.autograd.gradcheck(so3_exp, (w,))


def test_zero_corrections_leave_rays_unchanged_and_views_outside_training_alone():
    refine = PoseRefinement(torch.tensor([0, 2, 5]))
    gen = torch.Generator().manual_seed(1)
    o, d = torch.randn(6, 3, generator=gen), torch.randn(6, 3, generator=gen)
    views = torch.tensor([0, 1, 2, 5, 7, 2])
    o2, d2 = refine(views, o, d)
    assert torch.equal(o2, o) and torch.allclose(d2, d)
    with torch.no_grad():
        refine.delta.fill_(0.1)
    o3, d3 = refine(views, o, d)
    untouched = torch.tensor([False, True, False, False, True, False])  # views 1 and 7 are not trained
    assert torch.equal(o3[untouched], o[untouched]) and torch.equal(d3[untouched], d[untouched])
    assert not torch.allclose(o3[~untouched], o[~untouched])
    assert torch.allclose(d3.norm(dim=-1), d.norm(dim=-1), atol=1e-6)  # a rotation keeps lengths


def test_corrections_undo_a_known_pose_error():
    """Rays of two training views whose poses are off by a known rotation and translation: descent
    on the distance between the corrected rays' points and the true ones recovers the inverse."""
    gen = torch.Generator().manual_seed(0)
    n = 256
    views = torch.randint(0, 2, (n,), generator=gen)
    true_o = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.5, 2.0]])[views]
    true_d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    error_w = torch.tensor([[0.02, -0.01, 0.015], [-0.01, 0.02, 0.0]])
    error_u = torch.tensor([[0.01, 0.0, -0.02], [0.0, -0.015, 0.01]])
    # the given (wrong) rays: the true ones rotated about the camera centre and shifted
    given_d = (so3_exp(error_w)[views] @ true_d[:, :, None])[:, :, 0]
    given_o = true_o + error_u[views]
    refine = PoseRefinement(torch.tensor([0, 1]))
    opt = torch.optim.Adam(refine.parameters(), lr=2e-3)
    depth = torch.rand(n, 1, generator=gen) * 2 + 1
    for _ in range(800):
        o, d = refine(views, given_o, given_d)
        loss = ((o + d * depth) - (true_o + true_d * depth)).square().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 1e-7
    corrected = so3_exp(refine.delta[:, :3].detach()) @ so3_exp(error_w)
    assert torch.allclose(corrected, torch.eye(3).expand(2, 3, 3), atol=1e-3)
    assert torch.allclose(refine.delta[:, 3:].detach(), -error_u, atol=1e-3)
    rotation, translation = refine.magnitudes()
    assert 0.5 < rotation < 2.0 and 0.01 < translation < 0.03
