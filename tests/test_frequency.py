"""Frequency encoding against the formula gamma(p) = (p, sin(2^k s p), cos(2^k s p))_k."""

import math

import pytest
import torch

from ngpkit.encodings.frequency import FrequencyEncoding


def reference(p: torch.Tensor, n_freqs: int, include_input: bool, scale: float) -> torch.Tensor:
    """Feature by feature, in the documented order: [p | sin(f0 p) | cos(f0 p) | sin(f1 p) | ...]."""
    cols = []
    if include_input:
        cols += [p[:, d] for d in range(p.shape[1])]
    for k in range(n_freqs):
        f = (2.0**k) * scale
        cols += [torch.sin(f * p[:, d]) for d in range(p.shape[1])]
        cols += [torch.cos(f * p[:, d]) for d in range(p.shape[1])]
    return torch.stack(cols, dim=1)


@pytest.mark.parametrize("in_dim,n_freqs,include_input", [(3, 10, True), (3, 4, True), (2, 5, False), (1, 1, True)])
def test_values_match_formula(in_dim, n_freqs, include_input):
    g = torch.Generator().manual_seed(0)
    p = torch.rand(257, in_dim, generator=g, dtype=torch.float64) * 2 - 1
    enc = FrequencyEncoding(in_dim, n_freqs, include_input=include_input)
    out = enc(p)
    assert out.shape == (257, enc.output_dim)
    assert enc.output_dim == in_dim * (int(include_input) + 2 * n_freqs)
    torch.testing.assert_close(out, reference(p, n_freqs, include_input, math.pi), rtol=0, atol=1e-12)


def test_paper_dims_and_hand_values():
    assert FrequencyEncoding(3, 10).output_dim == 63
    assert FrequencyEncoding(3, 4).output_dim == 27
    # p = 0.25: sin(pi/4), cos(pi/4), sin(pi/2), cos(pi/2)
    out = FrequencyEncoding(1, 2)(torch.tensor([[0.25]], dtype=torch.float64))[0]
    r = math.sqrt(0.5)
    torch.testing.assert_close(out, torch.tensor([0.25, r, r, 1.0, 0.0], dtype=torch.float64), rtol=0, atol=1e-12)


def test_zero_freqs_is_identity_and_scale_one_is_original_code():
    p = torch.randn(10, 3)
    assert torch.equal(FrequencyEncoding(3, 0)(p), p)
    out = FrequencyEncoding(3, 3, scale=1.0)(p.double())
    torch.testing.assert_close(out, reference(p.double(), 3, True, 1.0), rtol=0, atol=1e-12)


def test_leading_batch_dims_and_errors():
    enc = FrequencyEncoding(3, 2)
    p = torch.randn(4, 5, 3)
    assert torch.equal(enc(p).reshape(20, -1), enc(p.reshape(20, 3)))
    with pytest.raises(ValueError, match="last dim 3"):
        enc(torch.randn(4, 2))
    with pytest.raises(ValueError):
        FrequencyEncoding(3, 0, include_input=False)
    with pytest.raises(ValueError):
        FrequencyEncoding(3, -1)
