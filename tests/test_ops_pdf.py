"""Inverse-CDF sampling (`ngpkit.ops.pdf`): closed forms on both backends, the native kernel
against the pure-PyTorch reference (with the exact total, the kernel's math) on fresh random
inputs, and the proposal sampler's inference quantiles going through it."""

from __future__ import annotations

import pytest
import torch

from ngpkit.ops import set_backend
from ngpkit.ops.pdf import invert_cdf, invert_cdf_torch


@pytest.fixture(params=["torch", "native"])
def backend(request):
    set_backend(request.param)
    yield request.param
    set_backend("auto")


def test_uniform_mass_over_uniform_bins_is_the_identity(backend):
    bins = torch.linspace(0.0, 1.0, 9).expand(5, 9)
    u = torch.rand(5, 17, generator=torch.Generator().manual_seed(1)).sort(dim=1).values
    torch.testing.assert_close(invert_cdf(bins, torch.ones(5, 8), u, 0.0), u, rtol=0, atol=1e-6)


def test_quantiles_of_two_bins(backend):
    """Bins [0, 0.5] and [0.5, 2] holding 1/4 and 3/4 of the mass: u = 1/4 is the shared edge,
    u = 5/8 halfway through the second bin, u = 1/8 halfway through the first."""
    bins, weights = torch.tensor([[0.0, 0.5, 2.0]]), torch.tensor([[1.0, 3.0]])
    out = invert_cdf(bins, weights, torch.tensor([[0.0, 0.125, 0.25, 0.625, 1.0]]), 0.0)
    torch.testing.assert_close(out, torch.tensor([[0.0, 0.25, 0.5, 1.25, 2.0]]), rtol=0, atol=1e-6)


def test_an_empty_bin_is_skipped(backend):
    """All mass in the last of three bins (no padding): every u lands in it."""
    bins, weights = torch.tensor([[0.0, 1.0, 2.0, 4.0]]), torch.tensor([[0.0, 0.0, 5.0]])
    out = invert_cdf(bins, weights, torch.tensor([[0.0, 0.5, 1.0]]), 0.0)
    torch.testing.assert_close(out, torch.tensor([[2.0, 3.0, 4.0]]), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype, atol", [(torch.float32, 1e-6), (torch.float64, 1e-10)])
@pytest.mark.parametrize("u_kind", ["quantiles", "sorted", "unsorted"])
def test_native_matches_reference(dtype, atol, u_kind):
    g = torch.Generator().manual_seed(10 * len(u_kind) + dtype.itemsize)
    n_rays, n_bins, n_samples = 777, 64, 33
    bins = torch.rand(n_rays, n_bins + 1, generator=g).sort(dim=1).values.to(dtype)
    weights = (torch.rand(n_rays, n_bins, generator=g) ** 4).to(dtype)  # peaked histograms, some near-empty bins
    weights[:50, 10:] = 0.0  # rows with empty bins (the padding keeps them reachable)
    weights[50:60] = 0.0
    weights[50:60, 7] = 1.0  # all mass in one bin
    if u_kind == "quantiles":
        u = torch.linspace(0.0, 1.0, n_samples, dtype=dtype).expand(n_rays, n_samples)  # rows of stride 0
    else:
        u = torch.rand(n_rays, n_samples, generator=g, dtype=dtype)
        u = u.sort(dim=1).values if u_kind == "sorted" else u
    for eps in (1e-3, 1e-5):
        set_backend("native")
        try:
            native = invert_cdf(bins, weights, u, eps)
        finally:
            set_backend("auto")
        reference = invert_cdf_torch(bins, weights, u, eps, exact_total=True)
        assert native.dtype == dtype and native.shape == (n_rays, n_samples)
        torch.testing.assert_close(native, reference, rtol=0, atol=atol)
    # one bin, one sample per row: the smallest shapes
    set_backend("native")
    try:
        single = invert_cdf(bins[:, :2], weights[:, :1], u[:, :1], 1e-3)
    finally:
        set_backend("auto")
    torch.testing.assert_close(single, invert_cdf_torch(bins[:, :2], weights[:, :1], u[:, :1], 1e-3, exact_total=True),
                               rtol=0, atol=atol)


def test_training_total_differs_from_the_exact_one_by_rounding_only():
    """The reference's two totals (torch.sum in float32 for training, rounded once for inference)
    place the same samples up to float32 rounding on well-conditioned histograms."""
    g = torch.Generator().manual_seed(7)
    bins = torch.rand(500, 33, generator=g).sort(dim=1).values
    weights = torch.rand(500, 32, generator=g)
    u = torch.rand(500, 17, generator=g).sort(dim=1).values
    torch.testing.assert_close(invert_cdf_torch(bins, weights, u, 1e-3),
                               invert_cdf_torch(bins, weights, u, 1e-3, exact_total=True), rtol=0, atol=1e-5)


def test_proposal_inference_quantiles_use_the_kernel(monkeypatch):
    """`_quantile_edges` without a generator (inference) samples through `invert_cdf` with the
    linspace quantiles; with one (training) it keeps `sample_pdf`."""
    import ngpkit.samplers.proposal as proposal

    calls = []
    real = proposal.invert_cdf
    monkeypatch.setattr(proposal, "invert_cdf", lambda *a: calls.append(a) or real(*a))
    s_edges = torch.linspace(0.0, 1.0, 11).expand(4, 11)
    weights = torch.rand(4, 10, generator=torch.Generator().manual_seed(3))
    edges = proposal._quantile_edges(s_edges, weights, 6, padding=1e-3, generator=None)
    assert len(calls) == 1 and edges.shape == (4, 7)
    expected = invert_cdf_torch(s_edges, weights, torch.linspace(0.0, 1.0, 7).expand(4, 7), 1e-3, exact_total=True)
    torch.testing.assert_close(edges, expected, rtol=0, atol=1e-6)
    proposal._quantile_edges(s_edges, weights, 6, padding=1e-3, generator=torch.Generator().manual_seed(0))
    assert len(calls) == 1
