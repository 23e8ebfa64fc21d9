"""Half-precision hash-grid tables: the native kernels against the reference (the float reference on
the table rounded to half), and the encoding's half copy kept current with its float32 table."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from test_hashgrid import _test_points, rel_err

from ngpkit.encodings import HashGridEncoding
from ngpkit.fields.ngp import NgpField
from ngpkit.ops.hashgrid import HashGridMeta, _HashEncodeNative, hash_encode_torch
from ngpkit.ops.native import load
from ngpkit.train.lazy_adam import LazyAdam


@pytest.fixture(scope="module")
def native():
    ext = load("hashgrid")
    assert ext is not None, "the hashgrid extension failed to build"
    return ext


def _table(meta: HashGridMeta, generator: torch.Generator) -> torch.Tensor:
    """Values that half precision rounds (most of them), some below its normal range."""
    table = torch.randn(meta.total_entries, meta.n_features, generator=generator)
    table[::7] *= 1e-5
    return table


def test_reference_reads_the_table_rounded_to_half():
    generator = torch.Generator().manual_seed(3)
    meta = HashGridMeta.create(3, 6, 2, 10, 4, 128)
    x = torch.rand(2000, 3, generator=generator)
    table = _table(meta, generator)
    rounded = table.half().float()
    assert not torch.equal(rounded, table)
    assert torch.equal(hash_encode_torch(x, table, meta, "fp16"), hash_encode_torch(x, rounded, meta))
    t = table.clone().requires_grad_()
    grad_out = torch.randn(2000, meta.output_dim, generator=generator)
    (g_half,) = torch.autograd.grad(hash_encode_torch(x, t, meta, "fp16"), t, grad_out)
    (g_full,) = torch.autograd.grad(hash_encode_torch(x, t, meta), t, grad_out)
    assert torch.equal(g_half, g_full)  # the gradient does not depend on the table's values


@pytest.mark.parametrize(
    "dim,n_features,log2_T,kind",
    [(3, 2, 12, "hash"), (2, 2, 10, "hash"), (3, 1, 10, "hash"), (3, 4, 11, "hash"), (2, 3, 8, "hash"),
     (3, 8, 9, "hash"), (3, 2, 30, "dense")],
)
def test_native_half_matches_reference(native, dim, n_features, log2_T, kind):
    generator = torch.Generator().manual_seed(500 + dim * 100 + n_features * 10 + log2_T)
    meta = HashGridMeta.create(dim, 8, n_features, log2_T, 4, 64 if kind == "dense" else 256, kind)
    x = _test_points(meta, 40011 if (dim, n_features) == (3, 2) and kind == "hash" else 3001, generator)
    table = _table(meta, generator)
    grad_out = torch.randn(x.shape[0], meta.output_dim, generator=generator)

    x_ref, t_ref = x.clone().requires_grad_(), table.clone().requires_grad_()
    out_ref = hash_encode_torch(x_ref, t_ref, meta, "fp16")
    gx_ref, gt_ref = torch.autograd.grad(out_ref, (x_ref, t_ref), grad_out)

    x_nat, t_nat = x.clone().requires_grad_(), table.clone().requires_grad_()
    out_nat = _HashEncodeNative.apply(x_nat, t_nat, meta, table.half())
    gx_nat, gt_nat = torch.autograd.grad(out_nat, (x_nat, t_nat), grad_out)

    assert out_nat.dtype == gt_nat.dtype == torch.float32
    assert torch.isfinite(out_nat).all() and torch.isfinite(gx_nat).all()
    assert rel_err(out_nat, out_ref) <= 1e-5
    assert rel_err(gt_nat, gt_ref) <= 1e-5
    assert rel_err(gx_nat, gx_ref) <= 1e-5
    # reading the float table instead would differ by far more than the kernels' rounding
    assert rel_err(out_nat, hash_encode_torch(x, table, meta)) > 1e-4


def test_native_half_deterministic_across_threads(native):
    generator = torch.Generator().manual_seed(8)
    meta = HashGridMeta.create(3, 6, 2, 10, 8, 128)
    x = torch.rand(6000, 3, generator=generator)
    table = _table(meta, generator).requires_grad_()
    half = table.detach().half()
    grad_out = torch.randn(6000, meta.output_dim, generator=generator)
    previous, results = torch.get_num_threads(), []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            out = _HashEncodeNative.apply(x, table, meta, half)
            results.append((out, *torch.autograd.grad(out, table, grad_out)))
    finally:
        torch.set_num_threads(previous)
    assert all(torch.equal(a, b) for a, b in zip(results[0], results[1]))


def _encoding(seed: int = 0) -> HashGridEncoding:
    torch.manual_seed(seed)
    return HashGridEncoding(3, 4, 2, 10, 4, 64, table_precision="fp16")


def _reads_rounded_table(enc: HashGridEncoding, x: torch.Tensor) -> bool:
    with torch.no_grad():
        return torch.allclose(enc(x), hash_encode_torch(x, enc.table.half().float(), enc.meta), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("optimizer", [torch.optim.Adam, partial(torch.optim.Adam, fused=True), LazyAdam])
def test_half_copy_follows_the_optimizer(optimizer):
    enc = _encoding()
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(1))
    group = {"params": [enc.table], "lr": 1e-2}
    opt = optimizer([{**group, "lazy": True}] if optimizer is LazyAdam else [group], eps=1e-15)
    for _ in range(3):
        before = enc.half_table().clone()
        opt.zero_grad()
        enc(x).square().sum().backward()
        opt.step()
        assert not torch.equal(enc.half_table(), before)  # the step moved the table; the copy followed
        assert _reads_rounded_table(enc, x)


def test_half_copy_follows_loads_and_edits():
    enc, other = _encoding(0), _encoding(1)
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(2))
    enc(x)
    state = other.state_dict()
    assert set(state) == {"table"} and state["table"].dtype == torch.float32  # only the master weights are saved
    enc.load_state_dict(state)
    assert torch.equal(enc(x), other(x)) and _reads_rounded_table(enc, x)
    with torch.no_grad():
        enc.table.mul_(3.0)
    assert _reads_rounded_table(enc, x)
    saved = _encoding(2)  # inference from a saved run reads the same rounding as training did
    saved.load_state_dict(enc.state_dict())
    with torch.inference_mode():
        assert torch.equal(saved(x), enc(x))


def test_field_carries_table_precision():
    field = NgpField(n_levels=4, log2_T=10, n_max=64, table_precision="fp16")
    assert field.encoding.table_precision == "fp16" and field.encoding.half_table().dtype == torch.float16
    assert NgpField(n_levels=4, log2_T=10, n_max=64).encoding.half_table() is None
