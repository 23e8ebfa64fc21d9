"""Real spherical harmonics: orthonormality by quadrature, closed-form values, symmetries."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ngpkit.encodings import SHEncoding, sh_encode
from ngpkit.encodings import sh as sh_module
from ngpkit.errors import NgpError


def _sphere_quadrature(n_theta: int = 12, n_phi: int = 24) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Legendre in z = cos(theta) times the uniform rule in phi: exact for polynomials of
    degree < 2 n_theta in z and trigonometric degree < n_phi in phi."""
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = np.arange(n_phi) * 2 * np.pi / n_phi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - zz**2)
    dirs = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3)
    weights = (wz[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None, :]).reshape(-1)
    return torch.from_numpy(dirs), torch.from_numpy(weights)


def _random_dirs(n: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=generator, dtype=torch.float64), dim=1)


def test_orthonormal_on_sphere():
    dirs, weights = _sphere_quadrature()
    assert weights.sum().item() == pytest.approx(4 * math.pi)
    y = sh_encode(dirs, 4)
    gram = (y * weights[:, None]).T @ y
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=1e-12)


def test_values_on_the_pole_and_axis():
    # On the z axis only the m = 0 functions survive, with Y_l0 = sqrt((2l + 1) / (4 pi)).
    y = sh_encode(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))[0]
    m0 = {0: 0, 1: 2, 2: 6, 3: 12}  # index of Y_l0 in band order m = -l..l
    for band, index in m0.items():
        assert y[index].item() == pytest.approx(math.sqrt((2 * band + 1) / (4 * math.pi)), rel=1e-12)
    others = [i for i in range(16) if i not in m0.values()]
    assert torch.all(y[others] == 0)
    # On the x axis: Y_11 = -sqrt(3 / (4 pi)) (Condon-Shortley phase), Y_22 = sqrt(15 / (16 pi)).
    y = sh_encode(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))[0]
    assert y[3].item() == pytest.approx(-math.sqrt(3 / (4 * math.pi)), rel=1e-12)
    assert y[8].item() == pytest.approx(math.sqrt(15 / (16 * math.pi)), rel=1e-12)


def test_constants_match_published_values():
    # The decimal constants of the real SH table used by Instant-NGP.
    published = {
        "C0": 0.28209479177387814,
        "C1": 0.48860251190291987,
        "C2_XY": 1.0925484305920792,
        "C2_XX": 0.54627421529603959,
        "C3_A": 0.59004358992664352,
        "C3_B": 2.8906114426405538,
        "C3_C": 0.45704579946446572,
        "C3_D": 0.3731763325901154,
        "C3_E": 1.4453057213202769,
    }
    for name, value in published.items():
        assert getattr(sh_module, name) == pytest.approx(value, rel=1e-14), name
    assert 3 * sh_module.C2_Z == pytest.approx(0.94617469575755997, rel=1e-14)
    assert sh_module.C2_Z == pytest.approx(0.31539156525251999, rel=1e-14)


def test_addition_theorem_and_parity():
    d = _random_dirs(200, 0)
    y = sh_encode(d)
    y_neg = sh_encode(-d)
    start = 0
    for band in range(4):
        block = slice(start, start + 2 * band + 1)
        # sum_m Y_lm(d)^2 = (2l + 1) / (4 pi) for every direction.
        total = (y[:, block] ** 2).sum(1)
        assert torch.allclose(total, torch.full_like(total, (2 * band + 1) / (4 * math.pi)), atol=1e-12)
        # Y_lm(-d) = (-1)^l Y_lm(d).
        assert torch.allclose(y_neg[:, block], (-1) ** band * y[:, block], atol=1e-12)
        start += 2 * band + 1


def test_degrees_are_prefixes_and_module():
    d = _random_dirs(10, 1).float()
    full = sh_encode(d, 4)
    for degree in (1, 2, 3):
        assert torch.equal(sh_encode(d, degree), full[:, : degree**2])
    enc = SHEncoding(3)
    assert enc.output_dim == 9
    assert enc(d.reshape(2, 5, 3)).shape == (2, 5, 9)
    with pytest.raises(NgpError, match="degree"):
        sh_encode(d, 5)
    with pytest.raises(NgpError, match="dimension 3"):
        sh_encode(d[:, :2])


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_in_place_encoding_matches_and_writes_only_its_columns(degree):
    dirs = _random_dirs(500, seed=degree).float()
    buffer = torch.full((500, degree**2 + 7), 7.0)
    got = sh_encode(dirs, degree, out=buffer[:, 3 : 3 + degree**2])
    assert torch.equal(got, sh_encode(dirs, degree))
    assert torch.equal(buffer[:, 3 : 3 + degree**2], got)
    assert bool((buffer[:, :3] == 7.0).all() and (buffer[:, 3 + degree**2 :] == 7.0).all())
    with pytest.raises(NgpError, match="out must be"):
        sh_encode(dirs, degree, out=torch.empty(500, degree**2 + 1))
    with pytest.raises(NgpError, match="without gradients"):
        sh_encode(dirs.requires_grad_(), degree, out=torch.empty(500, degree**2))
