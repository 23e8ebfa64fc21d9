"""Fused MLP: native kernel vs the PyTorch reference (forward and every gradient), reference gradcheck."""

from __future__ import annotations

import pytest
import torch

from ngpkit.errors import NgpError
from ngpkit.ops import get_backend, set_backend
from ngpkit.ops.mlp import fused_mlp, fused_mlp_torch
from ngpkit.ops.native import load

# (widths, output activation): the Instant-NGP density and colour nets, a wide 3-input net, odd widths.
SHAPES = [
    ((32, 64, 16), "none"),
    ((32, 64, 64, 3), "sigmoid"),
    ((3, 128, 128, 1), "exp"),
    ((16, 48, 64, 5), "relu"),
    ((48, 64, 20), "sigmoid"),  # input and output widths that are not multiples of 32 / 16
]
SIZES = [1, 37, 300, 1000]  # below, between and above the kernel's 128-row blocks


@pytest.fixture(scope="module")
def ext():
    module = load("mlp")
    assert module is not None, "the native extension failed to build"
    return module


@pytest.fixture
def native_backend():
    previous = get_backend()
    set_backend("native")
    yield
    set_backend(previous)


@pytest.fixture
def fp32_engine(ext):
    ext.set_amx_enabled(False)
    yield
    ext.set_amx_enabled(True)


def _problem(widths, n, seed, dtype=torch.float32, scale=1.0):
    gen = torch.Generator().manual_seed(seed)
    x = (torch.randn(n, widths[0], generator=gen, dtype=dtype) * scale).requires_grad_()
    ws = [
        (torch.randn(o, i, generator=gen, dtype=dtype) * (2.0 / i) ** 0.5).requires_grad_()
        for i, o in zip(widths[:-1], widths[1:])
    ]
    grad = torch.randn(n, widths[-1], generator=gen, dtype=dtype)
    return x, ws, grad


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| relative to max |b| (elementwise relative error is meaningless near zero)."""
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item() if b.numel() else 0.0


def _forward_backward(fn, x, ws, grad, **kw):
    y = fn(x, ws, **kw)
    grads = torch.autograd.grad(y, [x, *ws], grad)
    return y, grads


def _compare(x, ws, grad, out_act, precision, tol, ref_precision=None, hidden="relu"):
    kw = dict(hidden_activation=hidden, output_activation=out_act)
    y, g = _forward_backward(fused_mlp, x, ws, grad, precision=precision, **kw)
    yr, gr = _forward_backward(fused_mlp_torch, x, ws, grad, precision=ref_precision or precision, **kw)
    assert y.shape == yr.shape and y.dtype == torch.float32
    assert _rel(y, yr) <= tol, f"forward: {_rel(y, yr):.2e}"
    names = ["x"] + [f"W{k}" for k in range(len(ws))]
    for name, a, b in zip(names, g, gr):
        assert a.shape == b.shape
        assert _rel(a, b) <= tol, f"d{name}: {_rel(a, b):.2e}"


@pytest.mark.parametrize("widths,out_act", SHAPES)
@pytest.mark.parametrize("n", SIZES)
def test_fp32_parity(ext, native_backend, widths, out_act, n):
    x, ws, grad = _problem(widths, n, seed=n + len(widths))
    _compare(x, ws, grad, out_act, "fp32", 1e-5)


@pytest.mark.parametrize("widths,out_act", SHAPES)
@pytest.mark.parametrize("n", [37, 1000])
def test_bf16_matches_bf16_reference(ext, native_backend, widths, out_act, n):
    """Same roundings as the reference: only the fp32 accumulation order differs."""
    x, ws, grad = _problem(widths, n, seed=7 * n + len(widths))
    _compare(x, ws, grad, out_act, "bf16", 2e-3)


def _frobenius(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm().clamp_min(1e-12)).item()


@pytest.mark.parametrize("widths,out_act", SHAPES)
def test_bf16_close_to_fp32(ext, native_backend, widths, out_act):
    """bf16 vs the fp32 reference, on bf16-exact x and W so that only the in-network roundings differ.

    Without activations the chain is linear: forward and gradients agree to ~1e-2 elementwise.
    With ReLU, rounding flips a few masks (pre-activations within a bf16 ulp of zero), and each flip
    moves that row's gradient by a whole unit's contribution: gradients then agree to ~5% in norm.
    """
    for hidden, out, grad_tol, metric in (("none", "none", 2e-2, _rel), ("relu", out_act, 1e-1, _frobenius)):
        x, ws, grad = _problem(widths, 500, seed=3)
        with torch.no_grad():
            for t in (x, *ws):
                t.copy_(t.to(torch.bfloat16).float())
        kw = dict(hidden_activation=hidden, output_activation=out)
        y, g = _forward_backward(fused_mlp, x, ws, grad, precision="bf16", **kw)
        yr, gr = _forward_backward(fused_mlp_torch, x, ws, grad, precision="fp32", **kw)
        assert _rel(y, yr) <= 2e-2
        for a, b in zip(g, gr):
            assert metric(a, b) <= grad_tol, f"{hidden}: {metric(a, b):.2e}"


@pytest.mark.parametrize("widths,out_act", SHAPES[:2])
def test_bf16_emulation_engine(ext, native_backend, fp32_engine, widths, out_act):
    """Where AMX is missing, the fp32 engine rounds like the AMX engine; forced here."""
    assert not ext.amx_available()
    x, ws, grad = _problem(widths, 300, seed=11)
    _compare(x, ws, grad, out_act, "bf16", 2e-3)


def test_bf16_engines_agree(ext, native_backend):
    x, ws, grad = _problem((32, 64, 64, 3), 700, seed=5)
    y_a, g_a = _forward_backward(fused_mlp, x, ws, grad, output_activation="sigmoid", precision="bf16")
    ext.set_amx_enabled(False)
    try:
        y_b, g_b = _forward_backward(fused_mlp, x, ws, grad, output_activation="sigmoid", precision="bf16")
    finally:
        ext.set_amx_enabled(True)
    for a, b in zip((y_a, *g_a), (y_b, *g_b)):
        assert _rel(a, b) <= 2e-3


def test_hidden_none_and_single_layer(ext, native_backend):
    x, ws, grad = _problem((20, 32, 7), 130, seed=2)
    _compare(x, ws, grad, "none", "fp32", 1e-5, hidden="none")
    x, ws, grad = _problem((5, 9), 130, seed=4)  # one layer: no hidden width at all
    _compare(x, ws, grad, "sigmoid", "fp32", 1e-5)


@pytest.mark.parametrize("out_act,fn", [("none", lambda t: t), ("relu", torch.relu), ("sigmoid", torch.sigmoid), ("exp", torch.exp)])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_identity_weight_gives_activation(ext, native_backend, out_act, fn, precision):
    """One layer with W = I is the output activation itself (inputs exact in bf16)."""
    x = (torch.randint(-64, 64, (257, 16)).float() / 16).requires_grad_()
    w = torch.eye(16).requires_grad_()
    y = fused_mlp(x, [w], output_activation=out_act, precision=precision)
    torch.testing.assert_close(y, fn(x.detach()), rtol=2e-6, atol=1e-6)
    (dx,) = torch.autograd.grad(y.sum(), [x])
    expected = {"none": torch.ones_like(y), "relu": (y > 0).float(), "sigmoid": y * (1 - y), "exp": y}[out_act]
    torch.testing.assert_close(dx, expected.detach(), rtol=2e-6 if precision == "fp32" else 8e-3, atol=1e-6)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_zero_batch(ext, native_backend, precision):
    x, ws, grad = _problem((32, 64, 64, 3), 0, seed=0)
    y = fused_mlp(x, ws, output_activation="sigmoid", precision=precision)
    assert y.shape == (0, 3)
    grads = torch.autograd.grad(y, [x, *ws], grad)
    assert grads[0].shape == (0, 32)
    for w, g in zip(ws, grads[1:]):
        assert g.shape == w.shape and torch.count_nonzero(g) == 0


def test_weights_only_and_noncontiguous(ext, native_backend):
    x, ws, grad = _problem((32, 64, 16), 200, seed=9)
    xt = x.detach().t().contiguous().t()  # same values, transposed strides, no grad
    assert not xt.is_contiguous()
    g = torch.autograd.grad(fused_mlp(xt, ws), ws, grad)
    gr = torch.autograd.grad(fused_mlp_torch(xt, ws), ws, grad)
    for a, b in zip(g, gr):
        assert _rel(a, b) <= 1e-5


def test_single_thread_matches(ext, native_backend):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x, ws, grad = _problem((32, 64, 64, 3), 600, seed=21)
        _compare(x, ws, grad, "sigmoid", "fp32", 1e-5)
        _compare(x, ws, grad, "sigmoid", "bf16", 2e-3)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_gradients_are_bit_identical_across_runs_and_thread_counts(ext, native_backend, precision):
    """Weight gradients are summed per fixed slab of rows, so neither the dynamic schedule nor the
    thread count changes a bit of them (training runs are reproducible)."""
    x, ws, grad = _problem((32, 64, 64, 16), 20000, seed=5)  # 157 blocks: more than the 64 slabs
    threads = torch.get_num_threads()
    results = []
    try:
        for n_threads in (1, 2, 2, 3):
            torch.set_num_threads(n_threads)
            results.append(_forward_backward(fused_mlp, x, ws, grad, precision=precision)[1])
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)


@pytest.mark.parametrize("out_act", ["none", "relu", "sigmoid", "exp"])
@pytest.mark.parametrize("hidden", ["relu", "none"])
def test_reference_gradcheck(out_act, hidden):
    x, ws, _ = _problem((4, 8, 8, 3), 6, seed=1, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda x_, *w_: fused_mlp_torch(x_, list(w_), hidden, out_act), (x, *ws), eps=1e-6, atol=1e-5
    )


def test_reference_matches_closed_form():
    """Two layers by hand: sigmoid(W1 relu(W0 x))."""
    x, ws, _ = _problem((6, 16, 2), 10, seed=8, dtype=torch.float64)
    expected = torch.sigmoid(torch.relu(x @ ws[0].T) @ ws[1].T)
    torch.testing.assert_close(fused_mlp_torch(x, ws, output_activation="sigmoid"), expected)


def test_reference_bf16_rounds_operands():
    x = torch.tensor([[1.0 + 2.0**-10]])  # not representable in bf16: rounds to 1.0
    w = torch.tensor([[1.0]])
    assert fused_mlp_torch(x, [w], precision="bf16").item() == 1.0
    assert fused_mlp_torch(x, [w]).item() == 1.0 + 2.0**-10


def test_bad_inputs():
    x = torch.randn(4, 8)
    with pytest.raises(NgpError, match=r"weights\[1\]"):
        fused_mlp(x, [torch.randn(16, 8), torch.randn(3, 15)])
    with pytest.raises(NgpError, match="output_activation"):
        fused_mlp(x, [torch.randn(3, 8)], output_activation="tanh")
    with pytest.raises(NgpError, match="precision"):
        fused_mlp(x, [torch.randn(3, 8)], precision="fp16")
    with pytest.raises(NgpError, match=r"\(N, in\)"):
        fused_mlp(torch.randn(8), [torch.randn(3, 8)])


def test_unsupported_shape_falls_back_or_raises(ext):
    x, ws, grad = _problem((8, 20, 3), 50, seed=6)  # hidden width 20 is not a multiple of 16
    previous = get_backend()
    try:
        set_backend("auto")
        torch.testing.assert_close(fused_mlp(x, ws), fused_mlp_torch(x, ws), rtol=0, atol=0)
        set_backend("native")
        with pytest.raises(NgpError, match="multiples of 16"):
            fused_mlp(x, ws)
    finally:
        set_backend(previous)


@pytest.mark.parametrize("widths,out_act", SHAPES)
@pytest.mark.parametrize("n,groups", [(37, 37), (300, 20), (1000, 8), (1000, 1)])
def test_group_bias_parity(ext, native_backend, widths, out_act, n, groups):
    """Inference with a first-layer offset per group of rows: native = reference = the plain MLP of
    the rows with the shared columns appended, on fresh random inputs."""
    gen = torch.Generator().manual_seed(n + groups + len(widths))
    x, ws, _ = _problem(widths, n, seed=n + 3 * groups)
    shared = torch.randn(groups, 5, generator=gen)
    w_shared = torch.randn(widths[1], 5, generator=gen) * 0.4
    with torch.no_grad():
        bias = shared @ w_shared.t()
        y = fused_mlp(x, ws, output_activation=out_act, group_bias=bias)
        yr = fused_mlp_torch(x, ws, output_activation=out_act, group_bias=bias)
        joined = torch.cat([x, shared.repeat_interleave(n // groups, dim=0)], dim=1)
        plain = fused_mlp_torch(joined, [torch.cat([ws[0], w_shared], dim=1), *ws[1:]], output_activation=out_act)
    assert _rel(y, yr) <= 1e-5, f"native vs reference: {_rel(y, yr):.2e}"
    assert _rel(yr, plain) <= 1e-5, f"reference vs the joined input: {_rel(yr, plain):.2e}"
    assert _rel(y, fused_mlp_torch(x, ws, output_activation=out_act).detach()) > 1e-3  # the bias is applied


@pytest.mark.parametrize("widths,out_act", SHAPES)
@pytest.mark.parametrize("n,groups", [(1, 1), (37, 5), (300, 400), (1000, 64)])
def test_group_index_parity(ext, native_backend, widths, out_act, n, groups):
    """Rows naming their group (`group_index`, any groups in any order, G need not divide N):
    native = reference = the plain MLP of the rows with their group's shared columns appended."""
    gen = torch.Generator().manual_seed(7 * n + groups + len(widths))
    x, ws, _ = _problem(widths, n, seed=n + 5 * groups)
    shared = torch.randn(groups, 5, generator=gen)
    w_shared = torch.randn(widths[1], 5, generator=gen) * 0.4
    index = torch.randint(0, groups, (n,), generator=gen)
    with torch.no_grad():
        bias = shared @ w_shared.t()
        y = fused_mlp(x, ws, output_activation=out_act, group_bias=bias, group_index=index)
        yr = fused_mlp_torch(x, ws, output_activation=out_act, group_bias=bias, group_index=index)
        joined = torch.cat([x, shared.index_select(0, index)], dim=1)
        plain = fused_mlp_torch(joined, [torch.cat([ws[0], w_shared], dim=1), *ws[1:]], output_activation=out_act)
        # every row moved to the next group: other rows
        other = fused_mlp(x, ws, output_activation=out_act, group_bias=bias, group_index=(index + 1) % groups)
    assert _rel(y, yr) <= 1e-5, f"native vs reference: {_rel(y, yr):.2e}"
    assert _rel(yr, plain) <= 1e-5, f"reference vs the joined input: {_rel(yr, plain):.2e}"
    if groups > 1:
        assert _rel(y, other) > 1e-3  # each row reads its own group's offset


def test_group_index_bad_inputs(ext, native_backend):
    x = torch.randn(12, 8)
    ws = [torch.randn(16, 8), torch.randn(3, 16)]
    bias = torch.randn(5, 16)
    with torch.no_grad():
        with pytest.raises(NgpError, match=r"group_index must lie in \[0, 5\)"):
            fused_mlp(x, ws, group_bias=bias, group_index=torch.full((12,), 5))
        with pytest.raises(NgpError, match="group_index must be int64"):
            fused_mlp(x, ws, group_bias=bias, group_index=torch.zeros(11, dtype=torch.int64))
        with pytest.raises(NgpError, match="group_index must be int64"):
            fused_mlp(x, ws, group_bias=bias, group_index=torch.zeros(12, dtype=torch.int32))
        with pytest.raises(NgpError, match="none was given"):
            fused_mlp(x, ws, group_index=torch.zeros(12, dtype=torch.int64))


def test_group_bias_gradients_use_the_reference(ext):
    """With gradients (training), the group bias runs the reference, whose gradient reaches the bias."""
    x, ws, grad = _problem((16, 32, 4), 40, seed=11)
    bias = torch.randn(8, 32, requires_grad=True)
    y = fused_mlp(x, ws, group_bias=bias)
    (g_bias,) = torch.autograd.grad(y, [bias], grad)
    expected = fused_mlp_torch(x, ws, group_bias=bias)
    torch.testing.assert_close(y, expected)
    # closed form of d/d bias: the first layer's pre-activation gradient, summed over each group's 5 rows
    z = x.detach() @ ws[0].detach().t() + bias.detach().repeat_interleave(5, dim=0)
    dz = (grad @ ws[1].detach()) * (z > 0)
    torch.testing.assert_close(g_bias, dz.view(8, 5, 32).sum(dim=1), rtol=1e-5, atol=1e-5)


def test_group_bias_bad_shapes():
    x = torch.randn(12, 8)
    ws = [torch.randn(16, 8), torch.randn(3, 16)]
    with pytest.raises(NgpError, match="group_bias"):
        fused_mlp(x, ws, group_bias=torch.randn(5, 16))  # 5 does not divide 12
    with pytest.raises(NgpError, match="group_bias"):
        fused_mlp(x, ws, group_bias=torch.randn(4, 8))  # not the first layer's width


@pytest.mark.parametrize("out_act,expected", [("exp", torch.exp), ("sigmoid", torch.sigmoid)])
def test_output_activation_over_its_whole_range(ext, native_backend, out_act, expected):
    """The kernel's vector exp against torch's, elementwise, through an identity layer: every finite
    input of exp's range and beyond (overflow to inf, underflow through the denormals to 0), the
    infinities and NaN, in rows that fill the kernel's vectors and a ragged last block."""
    z = torch.cat([torch.linspace(-110.0, 95.0, 20_001), torch.randn(4_000) * 3,
                   torch.tensor([0.0, -0.0, float("inf"), -float("inf"), float("nan"), 88.72, -87.33, -103.9])])
    x = z[:, None].contiguous()
    y = fused_mlp(x, [torch.ones(1, 1)], hidden_activation="relu", output_activation=out_act)[:, 0]
    want = expected(z)
    assert torch.equal(torch.isnan(y), torch.isnan(want))
    assert torch.equal(torch.isinf(y), torch.isinf(want))
    finite = torch.isfinite(want)
    tiny = torch.finfo(torch.float32).tiny
    # within 4 ulp of the normal result, and within the smallest normal where the result is not one
    err = (y[finite] - want[finite]).abs()
    assert bool((err <= 4 * torch.finfo(torch.float32).eps * want[finite].abs() + tiny).all()), \
        float((err / want[finite].abs().clamp_min(tiny)).max())
