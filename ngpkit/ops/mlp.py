"""Fully fused tiny MLP (the tiny-cuda-nn idea on the CPU): y = act_out(W_L ... relu(W_1 relu(W_0 x))).

No biases, as in tiny-cuda-nn. ``weights[k]`` has shape (out_k, in_k) like ``nn.Linear.weight``.

Why fused: the Instant-NGP MLPs are tiny (32 -> 64 -> 16, 32 -> 64 -> 64 -> 3) but run on 2^18 samples,
so plain torch spends its time streaming 64 MB activation tensors through memory, not on FLOPs.
The native kernel (csrc/mlp.cpp) walks the batch in blocks of rows whose activations stay in the
L1/L2 cache, with the packed weights resident; the backward pass recomputes the hidden activations of
each block instead of storing them, and accumulates dW per thread (no atomics), reduced at the end.

Precision:
- ``"fp32"``: fp32 everywhere (AVX-512 FMA, AVX2 FMA, or a portable loop elsewhere).
- ``"bf16"``: the operands of every matmul (inputs, weights, hidden activations, and the gradients
  flowing back into each layer) are rounded to bfloat16, products are accumulated in fp32, and
  outputs, dx and dW are fp32. On CPUs with AMX this runs on the tile unit; elsewhere the fp32 kernel
  applies the same roundings, so the math is the same on every machine (up to fp32 summation order).
  The reference applies the same roundings too (``round_values`` / ``_RoundGradBF16``).

The native kernel ignores torch.autocast (precision is chosen by the argument, the output is fp32);
the reference, being plain torch, follows autocast like any torch code.

Widths: hidden widths must be multiples of 16 for the native kernel (64 and 128 are the main cases);
input and output widths may be anything (the kernel zero-pads them internally to 16 (fp32) or 32
(bf16) columns). Other shapes, non-fp32 inputs, or non-CPU tensors use the reference under backend
'auto'; backend 'native' raises NgpError for them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.autograd.function import once_differentiable

from ngpkit.errors import NgpError
from ngpkit.ops.backend import get_backend, use_native
from ngpkit.ops.rounding import round_values

HIDDEN_ACTIVATIONS = ("relu", "none")
OUTPUT_ACTIVATIONS = ("none", "relu", "sigmoid", "exp")
PRECISIONS = ("fp32", "bf16")


def _check(x: torch.Tensor, weights: Sequence[torch.Tensor], hidden: str, output: str, precision: str,
           group_bias: torch.Tensor | None = None, group_index: torch.Tensor | None = None) -> None:
    if hidden not in HIDDEN_ACTIVATIONS:
        raise NgpError(f"fused_mlp: hidden_activation must be one of {HIDDEN_ACTIVATIONS}, got {hidden!r}")
    if output not in OUTPUT_ACTIVATIONS:
        raise NgpError(f"fused_mlp: output_activation must be one of {OUTPUT_ACTIVATIONS}, got {output!r}")
    if precision not in PRECISIONS:
        raise NgpError(f"fused_mlp: precision must be one of {PRECISIONS}, got {precision!r}")
    if x.dim() != 2:
        raise NgpError(f"fused_mlp: x must be (N, in), got shape {tuple(x.shape)}")
    if len(weights) == 0:
        raise NgpError("fused_mlp: need at least one weight matrix")
    width = x.shape[1]
    for k, w in enumerate(weights):
        if w.dim() != 2 or w.shape[1] != width:
            raise NgpError(f"fused_mlp: weights[{k}] must be (out, {width}), got shape {tuple(w.shape)}")
        width = w.shape[0]
    if group_index is not None:
        if group_bias is None:
            raise NgpError("fused_mlp: group_index names rows of a group_bias; none was given")
        if group_index.shape != (x.shape[0],) or group_index.dtype != torch.int64:
            raise NgpError(f"fused_mlp: group_index must be int64 ({x.shape[0]},), got {group_index.dtype} "
                           f"{tuple(group_index.shape)}")
        if group_bias.dim() != 2 or group_bias.shape[1] != weights[0].shape[0]:
            raise NgpError(f"fused_mlp: group_bias must be (G, {weights[0].shape[0]}), got shape "
                           f"{tuple(group_bias.shape)}")
        if group_index.numel() and not (0 <= int(group_index.min()) and int(group_index.max()) < group_bias.shape[0]):
            raise NgpError(f"fused_mlp: group_index must lie in [0, {group_bias.shape[0]})")
    elif group_bias is not None and (group_bias.dim() != 2 or group_bias.shape[1] != weights[0].shape[0]
                                     or group_bias.shape[0] == 0 or x.shape[0] % group_bias.shape[0]):
        raise NgpError(f"fused_mlp: group_bias must be (G, {weights[0].shape[0]}) with G dividing the "
                       f"{x.shape[0]} rows, got shape {tuple(group_bias.shape)}")


class _RoundGradBF16(torch.autograd.Function):
    """Forward: identity. Backward: round the incoming gradient to bfloat16."""

    @staticmethod
    def forward(ctx, t: torch.Tensor) -> torch.Tensor:
        return t.view_as(t)

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:
        return g.to(torch.bfloat16).to(g.dtype)


def _activation(z: torch.Tensor, name: str) -> torch.Tensor:
    if name == "relu":
        return torch.relu(z)
    if name == "sigmoid":
        return torch.sigmoid(z)
    if name == "exp":
        return torch.exp(z)
    return z


def fused_mlp_torch(
    x: torch.Tensor,
    weights: Sequence[torch.Tensor],
    hidden_activation: str = "relu",
    output_activation: str = "none",
    precision: str = "fp32",
    group_bias: torch.Tensor | None = None,
    group_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """Reference: plain torch matmuls with exactly the math of the native kernel."""
    _check(x, weights, hidden_activation, output_activation, precision, group_bias, group_index)
    bf16 = precision == "bf16"
    h = x
    last = len(weights) - 1
    for k, w in enumerate(weights):
        if bf16:
            z = _RoundGradBF16.apply(round_values(h, torch.bfloat16) @ round_values(w, torch.bfloat16).t())
        else:
            z = h @ w.t()
        if k == 0 and group_bias is not None:
            z = z + (group_bias.index_select(0, group_index) if group_index is not None
                     else group_bias.repeat_interleave(x.shape[0] // group_bias.shape[0], dim=0))
        h = _activation(z, output_activation if k == last else hidden_activation)
    return h


_HID_CODE = {"none": 0, "relu": 1}
_OUT_CODE = {"none": 0, "relu": 1, "sigmoid": 2, "exp": 3}


class _FusedMLPFunction(torch.autograd.Function):
    """The native forward (or its output `precomputed`, see `fused_mlp`) and backward."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, hid: int, out: int, bf16: bool, precomputed: torch.Tensor | None,
                *weights: torch.Tensor) -> torch.Tensor:
        from ngpkit.ops.native import load

        y = precomputed if precomputed is not None else load("mlp").forward(x, list(weights), hid, out, bf16)
        ctx.save_for_backward(x, y, *weights)
        ctx.codes = (hid, out, bf16)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, dy: torch.Tensor):
        from ngpkit.ops.native import load

        x, y, *weights = ctx.saved_tensors
        hid, out, bf16 = ctx.codes
        dx, dws = load("mlp").backward(x, weights, y, dy.contiguous().float(), hid, out, bf16, ctx.needs_input_grad[0])
        return (dx if ctx.needs_input_grad[0] else None, None, None, None, None, *dws)


def native_supports(x: torch.Tensor, weights: Sequence[torch.Tensor], precision: str = "fp32",
                    group_bias: torch.Tensor | None = None) -> str | None:
    """None when the native kernel can run this call, else the reason it cannot."""
    if x.dtype != torch.float32 or any(w.dtype != torch.float32 for w in weights):
        return "the native kernel takes float32 x and weights"
    bad = [w.shape[0] for w in weights[:-1] if w.shape[0] % 16]
    if bad:
        return f"the native kernel needs hidden widths that are multiples of 16, got {bad}"
    if group_bias is not None:
        needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (x, group_bias, *weights))
        if needs_grad or precision != "fp32" or group_bias.dtype != torch.float32:
            return "the native kernel takes a group bias for fp32 inference only (no gradients)"
    return None


def runs_natively(x: torch.Tensor, weights: Sequence[torch.Tensor], precision: str = "fp32",
                  group_bias: torch.Tensor | None = None) -> bool:
    """Whether `fused_mlp` runs this call on the native kernel (else on the reference); raises
    where backend 'native' is forced and the kernel cannot run it (`native_supports`)."""
    if not use_native("mlp", x, *weights, *([] if group_bias is None else [group_bias])):
        return False
    reason = native_supports(x, weights, precision, group_bias)
    if reason is not None and get_backend() == "native":
        raise NgpError(f"fused_mlp: backend 'native' cannot run this call: {reason}")
    return reason is None


def fused_mlp(
    x: torch.Tensor,
    weights: Sequence[torch.Tensor],
    hidden_activation: str = "relu",
    output_activation: str = "none",
    precision: str = "fp32",
    group_bias: torch.Tensor | None = None,
    precomputed: torch.Tensor | None = None,
    group_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """(N, in) -> (N, out) through the bias-free MLP ``weights``; differentiable w.r.t. x and weights.

    ``group_bias`` (G, out_0): added to the first layer's pre-activations, row i taking row
    i // (N / G), i.e. one vector per group of N / G consecutive rows. It is the product of input
    columns that are constant over each group (a ray's direction over its samples), computed once
    per group by the caller; the native kernel runs it for fp32 inference (no gradients).
    ``group_index`` (N,) int64: row i takes group_bias[group_index[i]] instead (rows of any
    groups in any order, e.g. the visible samples of a march; G need not divide N).

    ``precomputed`` (N, out): this call's output as computed earlier (without gradients, from the
    same x and weights): the native path returns it instead of running the forward and
    differentiates as usual (its backward recomputes the hidden layers from x either way); the
    reference runs the forward again (the same values), as it must to differentiate.

    Dispatches to the native fused kernel where it is built and supports the call (see module doc),
    else to ``fused_mlp_torch``; both compute the same math.
    """
    _check(x, weights, hidden_activation, output_activation, precision, group_bias, group_index)
    if precomputed is not None and (group_bias is not None or precomputed.shape != (x.shape[0], weights[-1].shape[0])):
        raise NgpError(f"fused_mlp: precomputed must be ({x.shape[0]}, {weights[-1].shape[0]}) and comes without "
                       f"group_bias, got {tuple(precomputed.shape)}")
    if runs_natively(x, weights, precision, group_bias):
        ws = [w.contiguous() for w in weights]
        hid, out = _HID_CODE[hidden_activation], _OUT_CODE[output_activation]
        if group_bias is None:
            return _FusedMLPFunction.apply(x.contiguous(), hid, out, precision == "bf16",
                                           None if precomputed is None else precomputed.contiguous(), *ws)
        from ngpkit.ops.native import load

        rows = 0 if group_index is not None else x.shape[0] // group_bias.shape[0]
        return load("mlp").forward_grouped(x.contiguous(), ws, group_bias.contiguous(), rows,
                                           None if group_index is None else group_index.contiguous(), hid, out)
    return fused_mlp_torch(x, weights, hidden_activation, output_activation, precision, group_bias, group_index)


def resolve_precision(precision: str, device: torch.device | None = None) -> str:
    """'fp32' or 'bf16' for a precision setting; 'auto' is bf16 where the AMX kernel will run it:
    on an AMX CPU, for a model on the CPU (device None means the CPU), else fp32."""
    if precision == "auto":
        on_cpu = device is None or torch.device(device).type == "cpu"
        return "bf16" if on_cpu and bf16_uses_amx() else "fp32"
    if precision not in ("fp32", "bf16"):
        raise NgpError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    return precision


def bf16_uses_amx() -> bool:
    """True when precision='bf16' runs on AMX tiles here (else on the fp32 kernel with bf16 roundings)."""
    from ngpkit.ops.native import load

    ext = load("mlp")
    return bool(ext is not None and ext.amx_available())
