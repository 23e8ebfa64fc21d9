"""Multiresolution hash encoding: closed forms, hand-computed indices, and native-vs-reference parity."""

from __future__ import annotations

import math

import pytest
import torch

from ngpkit.encodings import DenseGridEncoding, HashGridEncoding
from ngpkit.errors import NgpError
from ngpkit.ops import backend
from ngpkit.ops.hashgrid import (
    HashGridMeta,
    _HashEncodeNative,
    hash_encode,
    hash_encode_torch,
    hash_indices_torch,
    level_resolutions,
)
from ngpkit.ops.native import load


@pytest.fixture(scope="module")
def native():
    """The native extension; building it must succeed on every machine with a C++ compiler."""
    ext = load("hashgrid")
    assert ext is not None, "the hashgrid extension failed to build"
    return ext


@pytest.fixture
def native_backend(native):
    previous = backend.get_backend()
    backend.set_backend("native")
    yield
    backend.set_backend(previous)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b|."""
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


def test_level_resolutions_closed_form():
    # b = 2 exactly: 16 * 2^l.
    assert level_resolutions(5, 16, 256) == [16, 32, 64, 128, 256]
    # Paper defaults: b = (2048 / 16)^(1/15) = 2^(7/15).
    got = level_resolutions(16, 16, 2048)
    expected = [math.floor(16 * 2 ** (7 * level / 15) + 1e-9) for level in range(16)]
    assert got == expected
    assert got[0] == 16 and got[-1] == 2048
    assert got[5] == 80  # 16 * 2^(35/15) = 80.63
    assert level_resolutions(1, 16, 2048) == [16]


def test_meta_dense_flags_and_offsets():
    meta = HashGridMeta.create(dim=3, n_levels=16, n_features=2, log2_T=19, n_min=16, n_max=2048)
    T = 2**19
    for level, n in enumerate(meta.resolutions):
        assert meta.dense[level] == ((n + 1) ** 3 <= T)
        size = meta.offsets[level + 1] - meta.offsets[level]
        assert size == ((n + 1) ** 3 if meta.dense[level] else T)
    # 16, 22, 30, 42, 58 are dense (59^3 = 205379 <= 2^19); 80 is the first hashed level (81^3 = 531441).
    assert meta.dense[:6] == (True, True, True, True, True, False)
    dense = HashGridMeta.create(dim=2, n_levels=3, n_features=2, log2_T=4, n_min=4, n_max=16, kind="dense")
    assert dense.dense == (True, True, True)
    assert dense.offsets == (0, 25, 25 + 81, 25 + 81 + 289)


def test_meta_rejects_bad_parameters():
    with pytest.raises(NgpError, match="dim"):
        HashGridMeta.create(dim=4)
    with pytest.raises(NgpError, match="kind"):
        HashGridMeta.create(kind="sparse")
    with pytest.raises(NgpError, match="n_min"):
        HashGridMeta.create(n_min=64, n_max=32)
    with pytest.raises(NgpError, match="entries"):
        HashGridMeta.create(dim=3, n_levels=2, n_min=16, n_max=4096, kind="dense")


def test_hash_index_hand_computed():
    meta = HashGridMeta.create()  # 3D, T = 2^19; level 5 has N = 80 and is hashed
    level, n = 5, 80
    assert meta.resolutions[level] == n and not meta.dense[level]
    # A point in cell (3, 5, 7) with fractions (0.25, 0.5, 0.75).
    x = torch.tensor([[3.25 / n, 5.5 / n, 7.75 / n]], dtype=torch.float64)
    index, weight = hash_indices_torch(x, meta)
    # Corner 0 = vertex (3, 5, 7):
    #   5 * 2654435761 = 13272178805 -> mod 2^32 = 387276917
    #   7 *  805459861 =  5638219027 -> mod 2^32 = 1343251731
    #   3 ^ 387276917 ^ 1343251731 = 1191511397 -> & (2^19 - 1) = 329061
    assert index[0, level, 0].item() == meta.offsets[level] + 329061
    # Corner 7 = vertex (4, 6, 8):
    #   6 * 2654435761 mod 2^32 = 3041712678,  8 * 805459861 mod 2^32 = 2148711592
    #   4 ^ 3041712678 ^ 2148711592 = 895379082 -> & (2^19 - 1) = 419466
    assert index[0, level, 7].item() == meta.offsets[level] + 419466
    # Corner weights are products of (1 - f) / f per axis: corner 0 = 0.75 * 0.5 * 0.25, corner 7 = 0.25 * 0.5 * 0.75.
    assert weight[0, level, 0].item() == pytest.approx(0.75 * 0.5 * 0.25)
    assert weight[0, level, 7].item() == pytest.approx(0.25 * 0.5 * 0.75)
    assert weight[0, level].sum().item() == pytest.approx(1.0)


def test_dense_index_coarse_level():
    meta = HashGridMeta.create()
    n = meta.resolutions[0]
    assert n == 16 and meta.dense[0]
    x = torch.tensor([[3.5 / n, 5.5 / n, 7.5 / n]], dtype=torch.float64)
    index, _ = hash_indices_torch(x, meta)
    res = n + 1
    assert index[0, 0, 0].item() == 3 + 17 * 5 + 17 * 17 * 7 == 2111
    # Corner c adds bit i of c along axis i: (1, 0, 0) -> +1, (0, 1, 0) -> +res, (0, 0, 1) -> +res^2.
    assert index[0, 0, 1].item() == 2111 + 1
    assert index[0, 0, 2].item() == 2111 + res
    assert index[0, 0, 4].item() == 2111 + res * res
    assert index[0, 0, 7].item() == 2111 + 1 + res + res * res


def _test_points(meta: HashGridMeta, n_random: int, generator: torch.Generator) -> torch.Tensor:
    """Random points, points exactly on cell borders of every level, the cube corners, points outside."""
    d = meta.dim
    parts = [torch.rand(n_random, d, generator=generator)]
    for n in meta.resolutions:
        k = torch.randint(0, n + 1, (16, d), generator=generator).double()
        on_border = k / n
        mixed = torch.where(torch.rand(16, d, generator=generator) < 0.5, on_border, torch.rand(16, d, generator=generator))
        parts += [on_border, mixed]
    corners = torch.tensor([[(c >> i) & 1 for i in range(d)] for c in range(2**d)], dtype=torch.float64)
    parts.append(corners)
    parts.append(torch.rand(64, d, generator=generator) * 3 - 1)  # mostly outside [0, 1]
    nan_rows = torch.rand(4, d, generator=generator, dtype=torch.float64)
    nan_rows[torch.arange(4), torch.arange(4) % d] = float("nan")  # NaN coordinates count as 0
    parts.append(nan_rows)
    return torch.cat(parts).float()


@pytest.mark.parametrize(
    "dim,n_features,log2_T,kind",
    [(3, 2, 12, "hash"), (2, 2, 10, "hash"), (3, 1, 10, "hash"), (3, 4, 11, "hash"), (2, 3, 8, "hash"),
     (3, 8, 9, "hash"), (3, 2, 30, "dense"), (2, 4, 30, "dense")],
)
def test_native_matches_reference(native, dim, n_features, log2_T, kind):
    generator = torch.Generator().manual_seed(dim * 100 + n_features * 10 + log2_T)
    n_max = 64 if kind == "dense" and dim == 3 else 256
    meta = HashGridMeta.create(dim, 8, n_features, log2_T, 4, n_max, kind)
    # More points than the native kernels' chunks (backward 16384, forward 32768) in the first case, and not a
    # multiple of their blocks.
    x = _test_points(meta, 40011 if (dim, n_features, kind) == (3, 2, "hash") else 3001, generator)
    table = torch.randn(meta.total_entries, n_features, generator=generator)
    grad_out = torch.randn(x.shape[0], meta.output_dim, generator=generator)

    x_ref = x.clone().requires_grad_()
    t_ref = table.clone().requires_grad_()
    out_ref = hash_encode_torch(x_ref, t_ref, meta)
    gx_ref, gt_ref = torch.autograd.grad(out_ref, (x_ref, t_ref), grad_out)

    x_nat = x.clone().requires_grad_()
    t_nat = table.clone().requires_grad_()
    out_nat = _HashEncodeNative.apply(x_nat, t_nat, meta)
    gx_nat, gt_nat = torch.autograd.grad(out_nat, (x_nat, t_nat), grad_out)

    assert torch.isfinite(out_ref).all() and torch.isfinite(out_nat).all()
    assert rel_err(out_nat, out_ref) <= 1e-5
    assert rel_err(gt_nat, gt_ref) <= 1e-5
    assert rel_err(gx_nat, gx_ref) <= 1e-5
    # Points outside the cube get no gradient along the clamped axes.
    outside = (x < 0) | (x > 1) | x.isnan()
    assert outside.any() and (gx_nat[outside] == 0).all()


def test_native_empty_input(native):
    meta = HashGridMeta.create(3, 4, 2, 10, 4, 64)
    x = torch.empty(0, 3)
    table = torch.randn(meta.total_entries, 2, requires_grad=True)
    out = _HashEncodeNative.apply(x, table, meta)
    assert out.shape == (0, 8)
    (grad,) = torch.autograd.grad(out, table, torch.empty(0, 8))
    assert torch.equal(grad, torch.zeros_like(table))


def test_native_deterministic_across_threads(native):
    generator = torch.Generator().manual_seed(7)
    meta = HashGridMeta.create(3, 6, 2, 10, 8, 128)
    x = torch.rand(5000, 3, generator=generator)
    table = torch.randn(meta.total_entries, 2, generator=generator, requires_grad=True)
    grad_out = torch.randn(5000, meta.output_dim, generator=generator)
    previous = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2, 1):
            torch.set_num_threads(threads)
            out = _HashEncodeNative.apply(x, table, meta)
            (grad,) = torch.autograd.grad(out, table, grad_out)
            results.append((out, grad))
    finally:
        torch.set_num_threads(previous)
    for out, grad in results[1:]:
        assert torch.equal(out, results[0][0]) and torch.equal(grad, results[0][1])


@pytest.mark.parametrize("dim", [2, 3])
def test_dense_levels_reproduce_linear_functions(native, dim):
    """A table holding a linear function of the vertex positions interpolates to that function."""
    generator = torch.Generator().manual_seed(dim)
    meta = HashGridMeta.create(dim, 4, 2, 30, 3, 24, "dense")
    a = torch.randn(2, dim, generator=generator, dtype=torch.float64)
    c = torch.randn(2, generator=generator, dtype=torch.float64)
    rows = []
    for n in meta.resolutions:
        axes = torch.meshgrid(*[torch.arange(n + 1, dtype=torch.float64)] * dim, indexing="ij")
        # Dense index = v_0 + res v_1 + res^2 v_2: axis 0 varies fastest.
        verts = torch.stack([ax.permute(*reversed(range(dim))).reshape(-1) for ax in axes], 1) / n
        rows.append(verts @ a.T + c)
    table = torch.cat(rows)
    x = torch.cat([torch.rand(500, dim, generator=generator, dtype=torch.float64),
                   torch.tensor([[0.0] * dim, [1.0] * dim], dtype=torch.float64)])
    expected = (x @ a.T + c).repeat(1, meta.n_levels)
    assert torch.allclose(hash_encode_torch(x, table, meta), expected, atol=1e-12)
    assert torch.allclose(_HashEncodeNative.apply(x, table, meta), expected, atol=1e-12)
    assert rel_err(_HashEncodeNative.apply(x.float(), table.float(), meta), expected.float()) <= 1e-5


def _gradcheck_inputs(dim: int, seed: int):
    generator = torch.Generator().manual_seed(seed)
    meta = HashGridMeta.create(dim, 3, 2, 6, 2, 8)  # N = 2, 4, 8; the finest (9^d > 64) is hashed
    assert not all(meta.dense)
    x = (torch.rand(12, dim, generator=generator, dtype=torch.float64) * 0.9 + 0.05).requires_grad_()
    table = torch.randn(meta.total_entries, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    return meta, x, table


@pytest.mark.parametrize("dim", [2, 3])
def test_gradcheck_reference(dim):
    meta, x, table = _gradcheck_inputs(dim, 11)
    assert torch.autograd.gradcheck(lambda x, t: hash_encode_torch(x, t, meta), (x, table))
    assert torch.autograd.gradgradcheck(lambda x, t: hash_encode_torch(x, t, meta), (x, table))


@pytest.mark.parametrize("dim", [2, 3])
def test_gradcheck_native_float64(native, dim):
    meta, x, table = _gradcheck_inputs(dim, 13)
    assert torch.autograd.gradcheck(lambda x, t: _HashEncodeNative.apply(x, t, meta), (x, table))


def test_native_refuses_second_order(native):
    meta, x, table = _gradcheck_inputs(3, 17)
    out = _HashEncodeNative.apply(x, table, meta)
    # The squared output makes the incoming gradient depend on the table, as an MLP's would.
    (gx,) = torch.autograd.grad(out.square().sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gx.sum().backward()


def test_hash_encode_dispatch(native_backend):
    generator = torch.Generator().manual_seed(3)
    meta = HashGridMeta.create(3, 4, 2, 10, 4, 64)
    x = torch.rand(300, 3, generator=generator, dtype=torch.float64).float()
    table = torch.randn(meta.total_entries, 2, generator=generator)
    native_out = hash_encode(x, table, meta)
    backend.set_backend("torch")
    torch_out = hash_encode(x, table, meta)
    assert rel_err(native_out, torch_out) <= 1e-5
    with pytest.raises(NgpError, match="points"):
        hash_encode(x[:, :2], table, meta)
    with pytest.raises(NgpError, match="table"):
        hash_encode(x, table[1:], meta)


def test_encoding_modules():
    enc = HashGridEncoding(dim=3, n_levels=6, n_features=2, log2_T=12, n_min=4, n_max=64)
    assert enc.output_dim == 12
    assert enc.table.shape == (enc.meta.total_entries, 2)
    assert enc.table.abs().max().item() <= 1e-4 and enc.table.std().item() > 1e-5
    x = torch.rand(2, 5, 3)
    out = enc(x)
    assert out.shape == (2, 5, 12)
    out.sum().backward()
    assert enc.table.grad is not None and enc.table.grad.abs().sum() > 0
    with pytest.raises(NgpError, match="dimension 3"):
        enc(torch.rand(4, 2))

    dense = DenseGridEncoding(dim=2, n_levels=3, n_features=4, n_min=4, n_max=16)
    assert dense.meta.kind == "dense" and all(dense.meta.dense)
    assert dense.table.shape == (5**2 + 9**2 + 17**2, 4)
    assert dense(torch.rand(7, 2)).shape == (7, 12)
