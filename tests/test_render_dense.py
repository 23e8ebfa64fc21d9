"""Dense volume rendering against closed forms of the quadrature."""

import math

import pytest
import torch

from ngpkit.ops.composite import composite
from ngpkit.volume import composite_dense, composite_intervals, render_weights

f64 = torch.float64


def test_constant_density_opacity():
    sigma0, dt, n = 0.7, 0.05, 40
    t = (torch.arange(n, dtype=f64) * dt)[None]
    sigma = torch.full((1, n), sigma0, dtype=f64)
    rgb = torch.full((1, n, 3), 0.25, dtype=f64)
    out = composite_dense(sigma, rgb, t, far_delta=dt)
    length = n * dt
    torch.testing.assert_close(out.opacity, torch.tensor([1 - math.exp(-sigma0 * length)], dtype=f64), rtol=1e-8, atol=0)
    torch.testing.assert_close(out.rgb, 0.25 * out.opacity[:, None].expand(1, 3))
    # T_i = exp(-sum_{j<i} sigma_j delta_j) (docs/design.md, "NeRF")
    _, trans, _ = render_weights(sigma, t, far_delta=dt)
    torch.testing.assert_close(trans[0], torch.exp(-sigma0 * dt * torch.arange(n, dtype=f64)), rtol=1e-8, atol=0)


def test_single_opaque_sample_gives_its_colour():
    t = torch.linspace(2.0, 6.0, 8, dtype=f64)[None]
    sigma = torch.zeros(1, 8, dtype=f64)
    sigma[0, 3] = 1e4
    rgb = torch.rand(1, 8, 3, dtype=f64, generator=torch.Generator().manual_seed(0))
    for white in (False, True):
        out = composite_dense(sigma, rgb, t, background=torch.ones(3) if white else None)
        torch.testing.assert_close(out.rgb, rgb[:, 3], rtol=0, atol=1e-8)
        torch.testing.assert_close(out.depth, t[:, 3], rtol=0, atol=1e-8)
        torch.testing.assert_close(out.opacity, torch.ones(1, dtype=f64), rtol=0, atol=1e-8)
        assert float(out.weights[0, 4:].abs().max()) < 1e-8


def test_background():
    t = torch.linspace(0.0, 1.0, 5, dtype=f64)[None].expand(2, 5)
    sigma = torch.zeros(2, 5, dtype=f64)
    sigma[1, 2] = math.log(2.0) / 0.25  # alpha = 1/2 over delta = 0.25
    rgb = torch.zeros(2, 5, 3, dtype=f64)
    rgb[1, 2] = torch.tensor([1.0, 0.0, 0.0])
    out = composite_dense(sigma, rgb, t, background=torch.ones(3))
    torch.testing.assert_close(out.rgb, torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.5, 0.5]], dtype=f64))
    black = composite_dense(sigma, rgb, t)
    torch.testing.assert_close(black.rgb, torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], dtype=f64))
    green = composite_dense(sigma, rgb, t, background=torch.tensor([0.0, 1.0, 0.0]))
    torch.testing.assert_close(green.rgb, torch.tensor([[0.0, 1.0, 0.0], [0.5, 0.5, 0.0]], dtype=f64))


def test_weights_are_a_sub_probability():
    g = torch.Generator().manual_seed(1)
    t = torch.sort(torch.rand(100, 32, generator=g, dtype=f64) * 4 + 2, dim=-1).values
    sigma = torch.rand(100, 32, generator=g, dtype=f64) * 5
    out = composite_dense(sigma, torch.rand(100, 32, 3, generator=g, dtype=f64), t, far_delta=0.01)
    w = out.weights
    assert (w >= 0).all() and (w.sum(-1) <= 1 + 1e-9).all()
    torch.testing.assert_close(out.opacity, w.sum(-1))


def test_depth_of_a_step_density():
    """sigma = 0 before t0 and sigma0 after: w_i = a (1-a)^i from t0, E[t] = t0 + dt (1-a)/a."""
    t0, dt, n, sigma0 = 3.0, 0.01, 2000, 2.0
    t = (torch.arange(n, dtype=f64) * dt)[None]
    sigma = torch.where(t >= t0 - 1e-9, sigma0, 0.0)
    out = composite_dense(sigma, torch.zeros(1, n, 3, dtype=f64), t)
    a = 1 - math.exp(-sigma0 * dt)
    expected = t0 + dt * (1 - a) / a  # ~ t0 + 1/sigma0 - dt/2
    # the far-delta sample absorbs the tail (1-a)^1700 ~ e^-34 at t = 19.99; the 1e-10 added to
    # each (1 - alpha) shifts T_i by a relative i * 1e-10, i.e. the depth by ~1e-7
    torch.testing.assert_close(out.depth, torch.tensor([expected], dtype=f64), rtol=0, atol=1e-6)
    assert abs(expected - (t0 + 1 / sigma0 - dt / 2)) < 1e-4


def test_direction_norm_scales_the_intervals():
    g = torch.Generator().manual_seed(2)
    t = torch.sort(torch.rand(6, 10, generator=g, dtype=f64), dim=-1).values
    sigma = torch.rand(6, 10, generator=g, dtype=f64) * 3
    rgb = torch.rand(6, 10, 3, generator=g, dtype=f64)
    k = torch.rand(6, generator=g, dtype=f64) + 0.5
    a = composite_dense(sigma, rgb, t, dirs_norm=k, far_delta=0.1)
    b = composite_dense(sigma * k[:, None], rgb, t, far_delta=0.1)
    for key in ("rgb", "opacity", "weights", "depth"):
        torch.testing.assert_close(getattr(a, key), getattr(b, key))


def test_gradients():
    g = torch.Generator().manual_seed(3)
    t = torch.sort(torch.rand(3, 6, generator=g, dtype=f64), dim=-1).values
    sigma = (torch.rand(3, 6, generator=g, dtype=f64) * 3).requires_grad_(True)
    rgb = torch.rand(3, 6, 3, generator=g, dtype=f64).requires_grad_(True)

    def f(s, c):
        out = composite_dense(s, c, t, far_delta=0.2, background=torch.ones(3))
        return out.rgb, out.depth

    assert torch.autograd.gradcheck(f, (sigma, rgb))


def test_shape_errors():
    with pytest.raises(ValueError, match="rgb"):
        composite_dense(torch.zeros(2, 4), torch.zeros(2, 4), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="dirs_norm"):
        composite_dense(torch.zeros(2, 4), torch.zeros(2, 4, 3), torch.zeros(2, 4), dirs_norm=torch.ones(3))


def test_composite_intervals_matches_the_packed_compositor():
    """The dense twin of the packed renderer's quadrature (proposal sampling's inference): the same
    colour, opacity and depth, including the samples dropped behind T < 1e-4."""
    g = torch.Generator().manual_seed(4)
    n_rays, k = 7, 12
    edges = torch.cumsum(torch.rand(n_rays, k + 1, generator=g, dtype=f64) * 0.3, dim=1)
    sigma = torch.rand(n_rays, k, generator=g, dtype=f64) * 6
    sigma[0, 2] = 1e3  # an opaque sample: everything behind it falls under the threshold
    rgb = torch.rand(n_rays, k, 3, generator=g, dtype=f64)
    t_mids, deltas = 0.5 * (edges[:, 1:] + edges[:, :-1]), edges[:, 1:] - edges[:, :-1]
    background = torch.tensor([0.2, 0.5, 0.9], dtype=f64)
    dense = composite_intervals(sigma, rgb, t_mids, deltas, background=background)
    rays = torch.arange(n_rays).repeat_interleave(k)
    packed = composite(sigma.reshape(-1), rgb.reshape(-1, 3), deltas.reshape(-1), t_mids.reshape(-1), rays, n_rays)
    torch.testing.assert_close(dense.opacity, packed.opacity, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dense.depth, packed.depth, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dense.rgb, packed.rgb + (1 - packed.opacity)[:, None] * background,
                               rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="composite_intervals"):
        composite_intervals(sigma, rgb[:, :-1], t_mids, deltas)


@pytest.mark.parametrize("seed", [0, 1])
def test_interval_alpha_is_expm1_to_float32_rounding_forward_and_backward(seed):
    """`interval_alpha` (float64 exp on the CPU, for speed) against -expm1(-tau) in float64, on
    fresh random optical depths over 15 decades and the edge cases 0, inf and 1e10; its gradient
    against expm1's in float32 and the closed form exp(-tau)."""
    from ngpkit.volume import interval_alpha

    g = torch.Generator().manual_seed(seed)
    tau = torch.cat([torch.rand(20000, generator=g) * 10.0,
                     10.0 ** (torch.rand(20000, generator=g) * 15.0 - 12.0),
                     torch.tensor([0.0, float("inf"), 1e10])]).requires_grad_(True)
    alpha = interval_alpha(tau)
    ref = -torch.expm1(-tau.detach().double())
    assert alpha.dtype == torch.float32
    seen = ref > 1e-9  # below that an interval adds nothing a float32 pixel can hold
    rel = ((alpha.detach().double() - ref).abs() / ref.clamp_min(1e-300))[seen]
    assert float(rel.max()) <= 1.2e-7  # float32 rounding (half an ulp is 6e-8)
    assert float((alpha.detach().double() - ref).abs().max()) <= 1e-15 + 1.2e-7 * float(ref.max())
    assert alpha[-3:].tolist() == [0.0, 1.0, 1.0]
    (grad,) = torch.autograd.grad(alpha.sum(), tau)
    (expm1_grad,) = torch.autograd.grad((-torch.expm1(-tau)).sum(), tau)  # expm1's own: 1 - alpha
    torch.testing.assert_close(grad, expm1_grad, rtol=0, atol=1.2e-7)
    assert float((grad.double() - torch.exp(-tau.detach().double())).abs().max()) <= 1.2e-7
