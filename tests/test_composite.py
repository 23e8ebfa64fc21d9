"""Packed compositing: closed forms, native vs reference (forward and backward), gradcheck."""

from __future__ import annotations

import math

import pytest
import torch

from ngpkit.errors import NgpError
from ngpkit.ops import set_backend
from ngpkit.ops.composite import composite, composite_torch, packed_info_from_indices


@pytest.fixture(params=["torch", "native"])
def backend(request):
    set_backend(request.param)
    yield request.param
    set_backend("auto")


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max abs difference relative to the largest magnitude of the reference."""
    scale = b.abs().max().clamp(min=1e-12)
    return float((a - b).abs().max() / scale)


def _random_batch(n_rays: int, dtype=torch.float32, seed: int = 0):
    """Rays with 0, 1 and many samples (up to 300), sorted ray indices, a mix of thin and opaque media."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 300, (n_rays,), generator=g)
    counts[0], counts[1], counts[2] = 0, 1, 0
    counts[3] = 1000
    ray_indices = torch.repeat_interleave(torch.arange(n_rays), counts)
    s = int(counts.sum())
    scale = torch.rand(n_rays, generator=g)[ray_indices] * 200.0  # some rays saturate, some stay thin
    sigmas = (torch.rand(s, generator=g) * scale).to(dtype)
    rgbs = torch.rand(s, 3, generator=g).to(dtype)
    deltas = (torch.rand(s, generator=g) * 0.01 + 1e-4).to(dtype)
    t_mids = (2.0 + torch.rand(s, generator=g) * 4.0).to(dtype)
    return sigmas, rgbs, deltas, t_mids, ray_indices, n_rays


@pytest.mark.parametrize("threshold", [0.0, 1e-4])
def test_constant_density_closed_form(backend, threshold):
    sigma, length, n, color = 1.7, 2.5, 400, torch.tensor([0.2, 0.5, 0.9])
    delta = length / n
    deltas = torch.full((n,), delta, dtype=torch.float64)
    t_mids = 2.0 + (torch.arange(n, dtype=torch.float64) + 0.5) * delta
    out = composite(
        torch.full((n,), sigma, dtype=torch.float64), color.double().expand(n, 3).contiguous(), deltas, t_mids,
        torch.zeros(n, dtype=torch.int64), 1, transmittance_threshold=threshold,
    )  # fmt: skip
    opacity = 1 - math.exp(-sigma * length)  # T never drops below 1e-4 here, so the threshold changes nothing
    assert out.opacity.item() == pytest.approx(opacity, rel=1e-12)
    assert torch.allclose(out.rgb[0], color.double() * opacity, rtol=1e-12)
    i = torch.arange(n, dtype=torch.float64)
    expected_w = torch.exp(-sigma * delta * i) * (1 - math.exp(-sigma * delta))
    assert torch.allclose(out.weights, expected_w, rtol=1e-10)
    assert out.depth.item() == pytest.approx(float((expected_w * t_mids).sum()), rel=1e-12)


def test_early_termination_drops_late_samples(backend):
    n, delta, sigma = 200, 0.05, 10.0  # T_i = exp(-0.5 i): below 1e-4 from i = 19 on
    out = composite(
        torch.full((n,), sigma), torch.rand(n, 3), torch.full((n,), delta), torch.arange(n).float(),
        torch.zeros(n, dtype=torch.int64), 1, transmittance_threshold=1e-4,
    )  # fmt: skip
    first_dropped = math.ceil(math.log(1e4) / (sigma * delta))
    assert bool((out.weights[first_dropped:] == 0).all())
    assert bool((out.weights[:first_dropped] > 0).all())
    assert out.opacity.item() == pytest.approx(1 - math.exp(-sigma * delta * first_dropped), rel=1e-5)


def test_empty_batch(backend):
    out = composite(torch.zeros(0), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0), torch.zeros(0, dtype=torch.int64), 4)
    assert out.rgb.shape == (4, 3) and out.opacity.shape == (4,) and out.weights.shape == (0,)
    assert float(out.rgb.abs().sum() + out.opacity.abs().sum() + out.depth.abs().sum()) == 0.0


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
@pytest.mark.parametrize("threshold", [0.0, 1e-4])
def test_native_matches_reference(dtype, tol, threshold):
    sigmas, rgbs, deltas, t_mids, ray_indices, n_rays = _random_batch(64, dtype, seed=int(threshold > 0))
    g = torch.Generator().manual_seed(7)
    up = [torch.randn(n_rays, 3, generator=g), torch.randn(n_rays, generator=g), torch.randn(n_rays, generator=g),
          torch.randn(sigmas.shape[0], generator=g)]  # fmt: skip
    results = {}
    for name in ("torch", "native"):
        set_backend(name)
        try:
            sig = sigmas.clone().requires_grad_()
            col = rgbs.clone().requires_grad_()
            out = composite(sig, col, deltas, t_mids, ray_indices, n_rays, transmittance_threshold=threshold)
            loss = sum((o * u.to(dtype)).sum() for o, u in zip(_fields(out), up))
            loss.backward()
            results[name] = [o.detach() for o in _fields(out)] + [sig.grad, col.grad]
        finally:
            set_backend("auto")
    names = ["rgb", "opacity", "depth", "weights", "d_sigma", "d_rgb"]
    for name, a, b in zip(names, results["native"], results["torch"]):
        assert a.dtype == dtype
        assert _rel(a, b) <= tol, name
    # the rays with zero samples render nothing
    assert float(results["native"][1][0]) == 0.0 and float(results["native"][1][2]) == 0.0


def test_native_backward_single_output():
    """Only the colour reaches the loss: the other output gradients arrive as None."""
    sigmas, rgbs, deltas, t_mids, ray_indices, n_rays = _random_batch(16, seed=3)
    grads = {}
    for name in ("torch", "native"):
        set_backend(name)
        try:
            sig = sigmas.clone().requires_grad_()
            out = composite(sig, rgbs, deltas, t_mids, ray_indices, n_rays)
            out.rgb.sum().backward()
            grads[name] = sig.grad
        finally:
            set_backend("auto")
    assert _rel(grads["native"], grads["torch"]) <= 1e-5


@pytest.mark.parametrize("threshold", [0.0, 1e-4])
def test_gradcheck(backend, threshold):
    g = torch.Generator().manual_seed(1)
    ray_indices = torch.tensor([0, 0, 0, 2, 3, 3, 3, 3, 3], dtype=torch.int64)
    s = ray_indices.shape[0]
    sigmas = (torch.rand(s, generator=g, dtype=torch.float64) * 30).requires_grad_()
    rgbs = torch.rand(s, 3, generator=g, dtype=torch.float64).requires_grad_()
    deltas = torch.rand(s, generator=g, dtype=torch.float64) * 0.3
    t_mids = torch.rand(s, generator=g, dtype=torch.float64) * 4

    def fn(sig, col):
        return _fields(composite(sig, col, deltas, t_mids, ray_indices, 4, transmittance_threshold=threshold))

    assert torch.autograd.gradcheck(fn, (sigmas, rgbs), eps=1e-6, atol=1e-8)


def test_reference_gradcheck_float64_direct():
    """The reference function itself (not through the dispatcher)."""
    g = torch.Generator().manual_seed(2)
    ray_indices = torch.tensor([1, 1, 1, 1, 2], dtype=torch.int64)
    sigmas = (torch.rand(5, generator=g, dtype=torch.float64) * 5).requires_grad_()
    rgbs = torch.rand(5, 3, generator=g, dtype=torch.float64).requires_grad_()
    deltas = torch.rand(5, generator=g, dtype=torch.float64)
    t_mids = torch.rand(5, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda a, b: _fields(composite_torch(a, b, deltas, t_mids, ray_indices, 3, 0.0)), (sigmas, rgbs)
    )


def test_packed_info_and_validation():
    ray_indices = torch.tensor([0, 0, 2, 2, 2, 4], dtype=torch.int64)
    info = packed_info_from_indices(ray_indices, 6)
    assert info.tolist() == [[0, 2], [2, 0], [2, 3], [5, 0], [5, 1], [6, 0]]
    x = torch.ones(6)
    with pytest.raises(NgpError, match="sorted"):
        composite(x, torch.ones(6, 3), x, x, torch.tensor([0, 1, 0, 1, 2, 2]), 3)
    with pytest.raises(NgpError, match="n_rays"):
        composite(x, torch.ones(6, 3), x, x, ray_indices, 3)
    with pytest.raises(NgpError, match="rgbs"):
        composite(x, torch.ones(6, 4), x, x, ray_indices, 6)


def _fields(out):
    """The four tensors of a composite, for gradcheck."""
    return out.rgb, out.opacity, out.depth, out.weights
