"""Proposal sampling (ngpkit.samplers.proposal): the weights, spacings, resampling and the
interlevel loss against closed forms and brute force, and the sampler's contract (K sorted
samples per ray inside the ray's interval, gradients to the proposal networks in training only)."""

from __future__ import annotations

import math

import pytest
import torch

from ngpkit.samplers.pdf import sample_pdf
from ngpkit.samplers.proposal import (
    ProposalSampler,
    Spacing,
    _outer_bound,
    _quantile_edges,
    anneal_factor,
    interlevel_loss,
    packed_from_edges,
)
from ngpkit.volume import dense_weights, packed_weights


def _random_edges(n_rays: int, n_bins: int, generator: torch.Generator) -> torch.Tensor:
    inner = torch.sort(torch.rand(n_rays, n_bins - 1, generator=generator, dtype=torch.float64), dim=-1).values
    return torch.cat([torch.zeros(n_rays, 1, dtype=torch.float64), inner, torch.ones(n_rays, 1, dtype=torch.float64)], 1)


def test_dense_weights_match_the_packed_weights_and_the_closed_form():
    g = torch.Generator().manual_seed(1)
    sigma = torch.rand(5, 9, generator=g, dtype=torch.float64) * 4
    edges = _random_edges(5, 9, g)
    deltas = edges[:, 1:] - edges[:, :-1]
    packed = packed_from_edges(edges)
    expected = packed_weights(sigma.reshape(-1), packed.deltas, packed.ray_indices, packed.packed_info).reshape(5, 9)
    assert torch.allclose(dense_weights(sigma, deltas), expected, atol=1e-12)
    # a constant density c over [0, 1] leaves transmittance exp(-c): the weights sum to 1 - exp(-c)
    total = dense_weights(torch.full((5, 9), 2.5, dtype=torch.float64), deltas).sum(-1)
    assert torch.allclose(total, torch.full((5,), 1 - math.exp(-2.5), dtype=torch.float64), atol=1e-12)


def test_packed_from_edges_keeps_every_interval_in_ray_order():
    edges = torch.tensor([[0.0, 0.5, 1.0], [2.0, 3.0, 5.0]])
    packed = packed_from_edges(edges)
    assert packed.ray_indices.tolist() == [0, 0, 1, 1]
    assert packed.t0.tolist() == [0.0, 0.5, 2.0, 3.0] and packed.t1.tolist() == [0.5, 1.0, 3.0, 5.0]
    assert packed.packed_info.tolist() == [[0, 2], [2, 2]]


def test_piecewise_spacing_is_linear_up_to_one_and_in_disparity_beyond():
    near, far = torch.tensor([0.2]), torch.tensor([10.0])  # g: 0.2 .. 2 - 1/10 = 1.9
    s = torch.tensor([[0.0, 0.4 / 1.7, 0.8 / 1.7, 1.3 / 1.7, 1.0]])  # g = 0.2, 0.6, 1.0, 1.5, 1.9
    t = Spacing("piecewise", near, far).to_t(s)
    assert torch.allclose(t, torch.tensor([[0.2, 0.6, 1.0, 2.0, 10.0]]), rtol=1e-5)


@pytest.mark.parametrize("kind", ["linear", "disparity"])
def test_spacings_span_the_ray_interval(kind):
    near, far = torch.tensor([0.5, 2.0]), torch.tensor([4.0, 100.0])
    s = torch.linspace(0, 1, 5).expand(2, 5)
    t = Spacing(kind, near, far).to_t(s)
    assert torch.allclose(t[:, 0], near) and torch.allclose(t[:, -1], far, rtol=1e-5)
    assert bool((t[:, 1:] > t[:, :-1]).all())
    steps = t if kind == "linear" else 1.0 / t  # equal steps in t, or in disparity
    assert torch.allclose(steps[:, 1:] - steps[:, :-1], (steps[:, 1:2] - steps[:, :1]).expand(2, 4), rtol=1e-4)


def test_sample_pdf_with_given_u_inverts_the_cdf():
    bins = torch.tensor([[0.0, 1.0, 3.0]])
    weights = torch.tensor([[1.0, 3.0]])  # CDF 0 -> 0.25 at t = 1 -> 1 at t = 3
    u = torch.tensor([[0.0, 0.125, 0.25, 0.625, 1.0]])
    t = sample_pdf(bins, weights, 5, deterministic=False, weight_eps=0.0, u=u)
    assert torch.allclose(t, torch.tensor([[0.0, 0.5, 1.0, 2.0, 3.0]]), atol=1e-6)


def test_quantile_edges_follow_the_histogram():
    s_edges = torch.linspace(0, 1, 11).expand(3, 11)
    uniform = _quantile_edges(s_edges, torch.full((3, 10), 0.1), 4, padding=0.0, generator=None)
    assert torch.allclose(uniform, torch.linspace(0, 1, 5).expand(3, 5), atol=1e-6)
    spike = torch.zeros(3, 10)
    spike[:, 6] = 1.0  # all weight in [0.6, 0.7]: every inner edge lands there
    edges = _quantile_edges(s_edges, spike, 8, padding=1e-4, generator=torch.Generator().manual_seed(0))
    assert edges[:, 0].eq(0).all() and edges[:, -1].eq(1).all()
    inner = edges[:, 1:-1]
    assert bool(((inner >= 0.59) & (inner <= 0.71)).all()), inner
    assert bool((edges[:, 1:] >= edges[:, :-1]).all())


def test_outer_bound_sums_the_overlapping_proposal_intervals():
    g = torch.Generator().manual_seed(3)
    s_final, s_prop = _random_edges(4, 7, g), _random_edges(4, 12, g)
    w_prop = torch.rand(4, 12, generator=g, dtype=torch.float64)
    bound = _outer_bound(s_final, s_prop, w_prop)
    for r in range(4):
        for k in range(7):
            a, b = s_final[r, k], s_final[r, k + 1]
            overlap = (s_prop[r, :-1] < b) & (s_prop[r, 1:] > a)
            assert float(bound[r, k]) == pytest.approx(float(w_prop[r][overlap].sum()), abs=1e-12)


def test_interlevel_loss_is_zero_for_a_bounding_proposal_and_trains_the_proposal_only():
    g = torch.Generator().manual_seed(4)
    s = _random_edges(3, 8, g)
    w = torch.rand(3, 8, generator=g, dtype=torch.float64) / 8
    assert float(interlevel_loss(s, w, [(s, w * 1.5)])) == 0.0
    # a proposal that puts no mass where the field has weight pays sum_k w_k
    loss = interlevel_loss(s, w, [(s, torch.zeros_like(w))], eps=1e-15)
    assert float(loss) == pytest.approx(float(w.sum(-1).mean()), rel=1e-6)
    field_w = w.clone().requires_grad_()
    proposal_w = (w / 2).clone().requires_grad_()
    interlevel_loss(s, field_w, [(s, proposal_w)]).backward()
    assert field_w.grad is None and proposal_w.grad is not None and bool((proposal_w.grad < 0).all())


def test_sampler_places_k_sorted_samples_inside_each_ray():
    torch.manual_seed(0)
    sampler = ProposalSampler((16, 8), (32, 64), n_levels=2, log2_T=10, hidden=8)
    g = torch.Generator().manual_seed(5)
    origins = torch.rand(6, 3, generator=g) * 0.2 + 0.4
    dirs = torch.nn.functional.normalize(torch.randn(6, 3, generator=g), dim=-1)
    near, far = torch.full((6,), 0.05), torch.full((6,), 0.5)
    for kind in ("linear", "disparity", "piecewise"):
        out = sampler(origins, dirs, Spacing(kind, near, far), 12, generator=g)
        samples = out.samples
        assert samples.n_samples == 6 * 12 and samples.packed_info[:, 1].eq(12).all()
        t0, t1 = samples.t0.reshape(6, 12), samples.t1.reshape(6, 12)
        assert torch.allclose(t0[:, 0], near) and torch.allclose(t1[:, -1], far)
        assert bool((t1 >= t0).all()) and torch.equal(t0[:, 1:], t1[:, :-1])
        assert len(out.histograms) == 2 and out.histograms[0][1].requires_grad
    with torch.no_grad():
        first = sampler(origins, dirs, Spacing("linear", near, far), 12).samples
        again = sampler(origins, dirs, Spacing("linear", near, far), 12).samples
    assert torch.equal(first.t0, again.t0)  # inference: exact quantiles, no randomness


def test_sampler_learns_to_concentrate_on_a_surface():
    """Trained with the interlevel loss on the weights of a thin opaque slab, the proposals move the
    final samples onto it."""
    torch.manual_seed(0)
    sampler = ProposalSampler((32, 16), (32, 64), n_levels=4, log2_T=12, hidden=16)
    optimizer = torch.optim.Adam(sampler.parameters(), lr=1e-2, eps=1e-15)
    g = torch.Generator().manual_seed(6)
    origins = torch.cat([torch.rand(256, 2, generator=g) * 0.6 + 0.2, torch.zeros(256, 1)], dim=1)
    dirs = torch.tensor([0.0, 0.0, 1.0]).expand(256, 3)
    near, far = torch.zeros(256), torch.ones(256)

    def slab_fraction() -> float:
        with torch.no_grad():
            mids = sampler(origins, dirs, Spacing("linear", near, far), 16).samples.t_mids
        return float(((mids > 0.6) & (mids < 0.7)).float().mean())

    before = slab_fraction()
    for _ in range(300):
        out = sampler(origins, dirs, Spacing("linear", near, far), 16, generator=g)
        mids = out.samples.t_mids.reshape(256, 16)
        sigma = torch.where((mids > 0.6) & (mids < 0.7), 200.0, 0.0)  # the field: an opaque slab at z in (0.6, 0.7)
        weights = dense_weights(sigma, (out.samples.t1 - out.samples.t0).reshape(256, 16))
        optimizer.zero_grad()
        interlevel_loss(out.s_edges, weights, out.histograms).backward()
        optimizer.step()
    after = slab_fraction()
    assert before < 0.2 and after > 0.5, (before, after)


def test_anneal_factor_is_nerfactos_schedule():
    assert anneal_factor(0, 1000) == 0.0 and anneal_factor(1000, 1000) == 1.0 and anneal_factor(5000, 1000) == 1.0
    x = 0.1
    assert anneal_factor(100, 1000) == pytest.approx(10 * x / (9 * x + 1))
    assert anneal_factor(0, 0) == 1.0  # no annealing


def test_annealed_sampling_starts_uniform_and_ends_at_the_proposals():
    """With anneal 0 the final partition is uniform in s whatever the proposals say; with 1 it is
    the proposals' quantiles; the histograms handed to the interlevel loss are the same either way."""
    torch.manual_seed(0)
    sampler = ProposalSampler((16, 8), (32, 64), n_levels=2, log2_T=10, hidden=8)
    with torch.no_grad():  # proposals with structure: random tables of a large scale
        for network in sampler.networks:
            network.encoding.table.normal_(0.0, 3.0, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(5)
    origins = torch.rand(6, 3, generator=g) * 0.2 + 0.4
    dirs = torch.nn.functional.normalize(torch.randn(6, 3, generator=g), dim=-1)
    spacing = Spacing("linear", torch.full((6,), 0.05), torch.full((6,), 0.5))
    with torch.no_grad():
        flat = sampler(origins, dirs, spacing, 12, anneal=0.0)
        followed = sampler(origins, dirs, spacing, 12, anneal=1.0)
        default = sampler(origins, dirs, spacing, 12)
    uniform = torch.linspace(0.0, 1.0, 13, dtype=flat.s_edges.dtype).expand(6, 13)
    torch.testing.assert_close(flat.s_edges, uniform, rtol=0, atol=1e-6)
    assert not torch.allclose(followed.s_edges, uniform, atol=1e-3)
    assert torch.equal(followed.s_edges, default.s_edges)
    torch.testing.assert_close(flat.histograms[0][1], followed.histograms[0][1])
