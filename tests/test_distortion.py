"""The distortion loss over packed samples against its definition (every pair of samples of a
ray), forward and backward, and its closed forms: one interval, two separated weights."""

from __future__ import annotations

import pytest
import torch

from ngpkit.ops.composite import packed_info_from_indices
from ngpkit.render.losses import distortion_loss
from ngpkit.volume import packed_weights


def brute_force(weights, t0, t1, ray_indices, n_rays):
    mids, lengths = (t0 + t1) / 2, t1 - t0
    out = []
    for r in range(n_rays):
        sel = ray_indices == r
        w, m, d = weights[sel], mids[sel], lengths[sel]
        out.append((w[:, None] * w[None, :] * (m[:, None] - m[None, :]).abs()).sum() + (w.square() * d).sum() / 3)
    return torch.stack(out)


def packed(counts, generator):
    ray_indices = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    steps = torch.rand(int(sum(counts)), generator=generator, dtype=torch.float64) * 0.1 + 0.01
    t0 = []
    for r, c in enumerate(counts):  # sorted, touching or with gaps, per ray
        gaps = torch.rand(c, generator=generator, dtype=torch.float64) * 0.05
        s = steps[ray_indices == r]
        t0.append(torch.cumsum(s + gaps, 0) - s)
    t0 = torch.cat(t0)
    return ray_indices, t0, t0 + steps, packed_info_from_indices(ray_indices, len(counts))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_pairwise_definition_forward_and_backward(seed):
    g = torch.Generator().manual_seed(seed)
    counts = [5, 0, 1, 9, 3]
    ray_indices, t0, t1, info = packed(counts, g)
    sigma = (torch.rand(ray_indices.numel(), generator=g, dtype=torch.float64) * 30).requires_grad_()
    w = packed_weights(sigma, t1 - t0, ray_indices, info)
    ours = distortion_loss(w, (t0 + t1) / 2, t1 - t0, ray_indices, info)
    ref = brute_force(w, t0, t1, ray_indices, len(counts))
    torch.testing.assert_close(ours, ref)
    coeff = torch.rand(len(counts), generator=g, dtype=torch.float64)
    (g_ours,) = torch.autograd.grad((ours * coeff).sum(), sigma)
    (g_ref,) = torch.autograd.grad((brute_force(packed_weights(sigma, t1 - t0, ray_indices, info), t0, t1, ray_indices,
                                                len(counts)) * coeff).sum(), sigma)
    torch.testing.assert_close(g_ours, g_ref)


def test_closed_forms():
    # one interval of length d with weight w: w^2 d / 3
    info = packed_info_from_indices(torch.tensor([0]), 1)
    loss = distortion_loss(torch.tensor([0.5]), torch.tensor([1.0]), torch.tensor([0.3]), torch.tensor([0]), info)
    torch.testing.assert_close(loss, torch.tensor([0.25 * 0.3 / 3]))
    # two points of weight 1/2 a distance D apart (zero length): 2 * 1/4 * D
    info = packed_info_from_indices(torch.tensor([0, 0]), 1)
    loss = distortion_loss(torch.tensor([0.5, 0.5]), torch.tensor([0.2, 1.2]), torch.zeros(2), torch.tensor([0, 0]), info)
    torch.testing.assert_close(loss, torch.tensor([0.5]))


def test_packed_weights_are_the_compositing_weights():
    g = torch.Generator().manual_seed(3)
    ray_indices, t0, t1, info = packed([4, 6], g)
    sigma = torch.rand(10, generator=g, dtype=torch.float64) * 10
    w = packed_weights(sigma, t1 - t0, ray_indices, info)
    for r in range(2):
        s, d = sigma[ray_indices == r], (t1 - t0)[ray_indices == r]
        alpha = 1 - torch.exp(-s * d)
        trans = torch.cumprod(torch.cat([torch.ones(1, dtype=torch.float64), 1 - alpha[:-1]]), 0)
        torch.testing.assert_close(w[ray_indices == r], trans * alpha)
