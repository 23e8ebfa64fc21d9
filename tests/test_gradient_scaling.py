"""Near-camera gradient scaling ("Floaters No More"): identity forward, the gradient times
min(1, (t / d)^2) backward, against the closed form on fresh random inputs."""

from __future__ import annotations

import pytest
import torch

from ngpkit.render.gradient_scaling import near_camera_scale, scale_gradient


def test_near_camera_scale_is_the_clamped_square():
    t = torch.tensor([0.0, 0.25, 0.5, 1.0, 2.0, 10.0], dtype=torch.float64)
    expected = torch.tensor([0.0, 0.0625, 0.25, 1.0, 1.0, 1.0], dtype=torch.float64)
    assert torch.equal(near_camera_scale(t, 1.0), expected)
    assert torch.allclose(near_camera_scale(t, 2.0), torch.tensor([0.0, 1 / 64, 1 / 16, 0.25, 1.0, 1.0],
                                                                  dtype=torch.float64))
    with pytest.raises(ValueError, match="positive"):
        near_camera_scale(t, 0.0)


@pytest.mark.parametrize("trailing", [(), (3,)])
def test_scale_gradient_forward_is_identity_and_backward_scales(trailing):
    gen = torch.Generator().manual_seed(7)
    value = torch.randn(50, *trailing, generator=gen, dtype=torch.float64, requires_grad=True)
    scale = torch.rand(50, generator=gen, dtype=torch.float64)
    weights = torch.randn(50, *trailing, generator=gen, dtype=torch.float64)
    out = scale_gradient(value, scale)
    assert torch.equal(out, value)
    (out * weights).sum().backward()
    expected = weights * scale.reshape(50, *([1] * len(trailing)))
    assert torch.allclose(value.grad, expected, rtol=0, atol=1e-15)


def test_scale_gradient_changes_only_the_scaled_branch():
    """Through a function of the value: d/dx f(g(x)) with g scaled is scale * f'(x)."""
    x = torch.linspace(0.1, 2.0, 11, dtype=torch.float64, requires_grad=True)
    scale = near_camera_scale(x.detach(), 1.0)
    torch.exp(scale_gradient(x, scale)).sum().backward()
    assert torch.allclose(x.grad, torch.exp(x.detach()) * scale)


def test_scale_gradient_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="does not lead"):
        scale_gradient(torch.zeros(4, 3), torch.ones(5))
