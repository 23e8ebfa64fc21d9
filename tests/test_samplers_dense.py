"""Stratified and inverse-CDF (hierarchical) sampling against their closed forms."""

import numpy as np
import pytest
import torch

from ngpkit.samplers.pdf import hierarchical_samples, sample_pdf
from ngpkit.samplers.stratified import bin_edges, stratified_samples


def test_stratified_samples_lie_in_their_bins():
    near = torch.tensor([2.0, 0.5, 1.0], dtype=torch.float64)
    far = torch.tensor([6.0, 1.0, 100.0], dtype=torch.float64)
    n = 64
    g = torch.Generator().manual_seed(0)
    t = stratified_samples(near, far, n, perturb=True, generator=g)
    assert t.shape == (3, n)
    i = torch.arange(n, dtype=torch.float64)
    lo = near[:, None] + i / n * (far - near)[:, None]
    hi = near[:, None] + (i + 1) / n * (far - near)[:, None]
    assert (t >= lo).all() and (t <= hi).all()
    assert (t[:, 1:] >= t[:, :-1]).all()
    mid = stratified_samples(near, far, n, perturb=False)
    torch.testing.assert_close(mid, 0.5 * (lo + hi), rtol=0, atol=1e-12)


def test_stratified_jitter_is_uniform_within_bins():
    r, n = 2000, 16
    near, far = torch.zeros(r, dtype=torch.float64), torch.full((r,), 16.0, dtype=torch.float64)
    t = stratified_samples(near, far, n, perturb=True, generator=torch.Generator().manual_seed(1))
    frac = (t - torch.arange(n, dtype=torch.float64)).flatten()  # position inside the unit bin
    # U(0, 1): mean 1/2, variance 1/12; 32000 draws -> standard error of the mean 0.0016
    assert abs(float(frac.mean()) - 0.5) < 0.01
    assert abs(float(frac.var()) - 1 / 12) < 0.005
    assert float(frac.min()) >= 0 and float(frac.max()) <= 1
    again = stratified_samples(near, far, n, perturb=True, generator=torch.Generator().manual_seed(1))
    assert torch.equal(t, again)


def test_lindisp_bins_even_in_disparity():
    near, far = torch.tensor([1.0], dtype=torch.float64), torch.tensor([10.0], dtype=torch.float64)
    edges = bin_edges(near, far, 8, lindisp=True)
    disp = 1.0 / edges[0]
    torch.testing.assert_close(disp[1:] - disp[:-1], torch.full((8,), (0.1 - 1.0) / 8, dtype=torch.float64))
    t = stratified_samples(near, far, 8, perturb=True, lindisp=True, generator=torch.Generator().manual_seed(2))
    assert (t >= edges[:, :-1]).all() and (t <= edges[:, 1:]).all()
    with pytest.raises(ValueError, match="near > 0"):
        stratified_samples(torch.zeros(1), torch.ones(1), 4, perturb=False, lindisp=True)


def test_sample_pdf_matches_histogram():
    # bins of unequal width, weights [1, 0, 3, 0]
    edges = torch.tensor([0.0, 1.0, 3.0, 4.0, 6.0], dtype=torch.float64)
    weights = torch.tensor([1.0, 0.0, 3.0, 0.0], dtype=torch.float64)
    r, n = 64, 4096
    t = sample_pdf(edges.expand(r, 5), weights.expand(r, 4), n, deterministic=False,
                   generator=torch.Generator().manual_seed(3))
    assert t.shape == (r, n)
    assert (t[:, 1:] >= t[:, :-1]).all()
    total = r * n
    counts = np.histogram(t.numpy().ravel(), bins=edges.numpy())[0]
    p = (weights.numpy() + 1e-5) / (weights.numpy() + 1e-5).sum()
    expected = p * total
    # zero-weight bins: expected ~0.66 samples each out of 262144
    assert counts[1] <= 10 and counts[3] <= 10
    # occupied bins: binomial z-scores well inside 5 sigma
    for k in (0, 2):
        z = (counts[k] - expected[k]) / np.sqrt(expected[k] * (1 - p[k]))
        assert abs(z) < 5, (k, counts[k], expected[k])
    # the density is constant inside a bin: samples in [3, 4) are uniform there
    inside = t[(t >= 3) & (t < 4)]
    assert abs(float(inside.mean()) - 3.5) < 5 * np.sqrt(1 / 12 / inside.numel())


def test_sample_pdf_deterministic_quantiles():
    edges = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0], [-1.0, 0.0, 0.5, 2.0, 2.5]], dtype=torch.float64)
    weights = torch.tensor([[1.0, 0.0, 3.0, 0.0], [0.2, 0.5, 0.1, 0.7]], dtype=torch.float64)
    n = 9
    t = sample_pdf(edges, weights, n, deterministic=True)
    u = np.linspace(0.0, 1.0, n)
    for row in range(2):
        w = weights[row].numpy() + 1e-5
        cdf = np.concatenate([[0.0], np.cumsum(w / w.sum())])
        np.testing.assert_allclose(t[row].numpy(), np.interp(u, cdf, edges[row].numpy()), rtol=0, atol=1e-9)
    # by hand for [1, 0, 3, 0] on unit bins: u = 1/8 -> middle of bin 0, u = 5/8 -> middle of bin 2, u = 1 -> far end
    np.testing.assert_allclose(t[0, [0, 1, 5, 8]].numpy(), [0.0, 0.5, 2.5, 4.0], atol=1e-4)


def test_sample_pdf_has_no_gradient_and_checks_shapes():
    w = torch.rand(3, 5, requires_grad=True)
    t = sample_pdf(torch.linspace(0, 1, 6).expand(3, 6), w, 7, deterministic=False)
    assert not t.requires_grad
    with pytest.raises(ValueError, match="M\\+1"):
        sample_pdf(torch.rand(3, 5), w, 7, deterministic=True)


def test_hierarchical_samples_follow_the_coarse_weights():
    r, nc, nf = 8, 16, 32
    t_coarse = stratified_samples(torch.full((r,), 2.0), torch.full((r,), 6.0), nc, perturb=True,
                                  generator=torch.Generator().manual_seed(4))
    weights = torch.zeros(r, nc)
    k = 6
    weights[:, k] = 1.0  # all the mass on coarse sample k
    t_all = hierarchical_samples(t_coarse, weights, nf, deterministic=False, generator=torch.Generator().manual_seed(5))
    assert t_all.shape == (r, nc + nf)
    assert (t_all[:, 1:] >= t_all[:, :-1]).all()
    for row in range(r):  # every coarse sample is kept
        assert torch.isin(t_coarse[row], t_all[row]).all()
    mids = 0.5 * (t_coarse[:, 1:] + t_coarse[:, :-1])
    fine = torch.stack([row[~torch.isin(row, c)] for row, c in zip(t_all, t_coarse)])
    assert fine.shape == (r, nf)
    in_bin = (fine >= mids[:, k - 1 : k]) & (fine <= mids[:, k : k + 1])
    # the other 13 bins hold 13e-5 / (1 + 14e-5) of the mass: at most a stray sample
    assert int((~in_bin).sum()) <= 2
    det = hierarchical_samples(t_coarse, weights, nf, deterministic=True)
    assert (det[:, 1:] >= det[:, :-1]).all() and det.shape == (r, nc + nf)
