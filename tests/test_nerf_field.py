"""NeRF MLP: architecture (closed-form parameter count), skip wiring, view-direction handling."""

import pytest
import torch

from ngpkit.fields.nerf import NeRFField


def linear_params(n_in: int, n_out: int) -> int:
    return n_in * n_out + n_out


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_paper_parameter_count():
    # gamma(x): 3 + 3*2*10 = 63, gamma(d): 3 + 3*2*4 = 27; skip after layer 5 -> layer 6 takes 256 + 63
    trunk = linear_params(63, 256) + 6 * linear_params(256, 256) + linear_params(256 + 63, 256)
    heads = linear_params(256, 1) + linear_params(256, 256) + linear_params(256 + 27, 128) + linear_params(128, 3)
    field = NeRFField()
    assert count(field) == trunk + heads == 595_844
    assert [layer.in_features for layer in field.trunk] == [63, 256, 256, 256, 256, 319, 256, 256]
    # no view dependence: rgb + sigma straight from the trunk
    assert count(NeRFField(use_viewdirs=False)) == trunk + linear_params(256, 4)
    # no PE: raw xyz in, raw d in
    no_pe = NeRFField(pos_freqs=0, dir_freqs=0)
    assert count(no_pe) == (
        linear_params(3, 256) + 6 * linear_params(256, 256) + linear_params(259, 256)
        + linear_params(256, 1) + linear_params(256, 256) + linear_params(259, 128) + linear_params(128, 3)
    )


def test_small_preset_parameter_count():
    field = NeRFField(pos_freqs=6, dir_freqs=2, depth=4, width=64, skip=(1,))
    n_pos, n_dir = 3 + 36, 3 + 12
    expected = (
        linear_params(n_pos, 64) + linear_params(64, 64) + linear_params(64 + n_pos, 64) + linear_params(64, 64)
        + linear_params(64, 1) + linear_params(64, 64) + linear_params(64 + n_dir, 32) + linear_params(32, 3)
    )
    assert count(field) == expected


def test_output_shapes_and_ranges():
    torch.manual_seed(0)
    field = NeRFField(depth=4, width=64, skip=(2,))
    x, d = torch.rand(100, 3) * 2 - 1, torch.randn(100, 3)
    sigma, rgb = field(x, d)
    assert sigma.shape == (100,) and rgb.shape == (100, 3)
    assert (sigma >= 0).all() and (rgb > 0).all() and (rgb < 1).all()
    assert torch.equal(field.density(x), sigma)
    soft_sigma, _ = NeRFField(depth=4, width=64, skip=(2,), sigma_activation="softplus")(x, d)
    assert (soft_sigma > 0).all()


@pytest.mark.parametrize("use_viewdirs", [True, False])
def test_skip_carries_the_input(use_viewdirs):
    """Zero the layer before the skip: the trunk then only sees x through the concatenation."""
    torch.manual_seed(1)
    x = (torch.rand(64, 3) * 2 - 1).requires_grad_(True)
    d = torch.randn(64, 3)
    grads = {}
    for skip in [(4,), ()]:
        field = NeRFField(use_viewdirs=use_viewdirs, skip=skip, width=64)
        with torch.no_grad():
            field.trunk[4].weight.zero_()
            field.trunk[4].bias.zero_()
        sigma, rgb = field(x, d)
        (gx,) = torch.autograd.grad(rgb.sum() + sigma.sum(), x)
        grads[skip] = gx
    assert grads[(4,)].abs().sum() > 1e-3  # through the skip
    assert torch.equal(grads[()], torch.zeros_like(x))  # without it the path is cut


def test_no_viewdirs_ignores_dirs_exactly():
    torch.manual_seed(2)
    field = NeRFField(use_viewdirs=False, depth=4, width=64, skip=(1,))
    x = torch.rand(50, 3)
    s0, c0 = field(x, None)
    s1, c1 = field(x, torch.randn(50, 3))
    s2, c2 = field(x, torch.randn(50, 3))
    assert torch.equal(s0, s1) and torch.equal(s0, s2)
    assert torch.equal(c0, c1) and torch.equal(c0, c2)


def test_viewdirs_change_colour_not_density():
    torch.manual_seed(3)
    field = NeRFField(depth=4, width=64, skip=(1,))
    x, d1, d2 = torch.rand(50, 3), torch.randn(50, 3), torch.randn(50, 3)
    s1, c1 = field(x, d1)
    s2, c2 = field(x, d2)
    assert torch.equal(s1, s2)
    assert (c1 - c2).abs().max() > 1e-4
    # directions are normalised: scaling them changes nothing
    s3, c3 = field(x, d1 * 7.5)
    torch.testing.assert_close(c3, c1, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="dirs"):
        field(x, None)


def test_density_noise_is_reproducible():
    torch.manual_seed(4)
    field = NeRFField(depth=2, width=32, skip=(), sigma_activation="softplus")
    x, d = torch.rand(40, 3), torch.randn(40, 3)
    clean, _ = field(x, d)
    a, _ = field(x, d, sigma_noise_std=1.0, generator=torch.Generator().manual_seed(9))
    b, _ = field(x, d, sigma_noise_std=1.0, generator=torch.Generator().manual_seed(9))
    assert torch.equal(a, b) and not torch.allclose(a, clean)


def test_bad_config():
    with pytest.raises(ValueError, match="skip"):
        NeRFField(depth=4, skip=(3,))
    with pytest.raises(ValueError, match="sigma_activation"):
        NeRFField(sigma_activation="exp")
