"""Multiresolution hash encoding (Instant-NGP, Müller et al. 2022) as a differentiable op.

Convention (the same in the PyTorch reference and the native kernel):

* Level l has N_l = floor(N_min * b^l) cells per axis, b = exp((ln N_max - ln N_min) / (L - 1)),
  and vertices 0..N_l, i.e. a resolution of N_l + 1 vertices per axis.
* A point x is clamped to [0, 1]^d: points outside the unit cube take the value of the nearest
  border point, NaN coordinates count as 0, and the gradient with respect to x is zero strictly
  outside and one-sided at x = 0 and x = 1. Then pos = x * N_l, cell = min(floor(pos), N_l - 1),
  frac = pos - cell, so x = k / N_l lies exactly on a vertex and x = 1 uses the last cell with
  frac = 1.
* A level whose dense grid (N_l + 1)^d fits into T = 2^log2_T entries is indexed densely,
  index = v_0 + res * v_1 + res^2 * v_2; every other level hashes,
  index = (v_0 * 1 XOR v_1 * 2654435761 XOR v_2 * 805459861) mod 2^32 mod T. The reference does
  this in int64 and masks with T - 1, which is exact because T divides 2^32.
* Corner c of a cell has offset bit i = (c >> i) & 1 along axis i; its d-linear weight is the
  product over axes, in axis order, of frac_i (bit set) or 1 - frac_i.
* All levels live in one table of shape (total_entries, F); level l owns rows
  offsets[l]..offsets[l+1]. Output is (N, L * F), level-major: columns l*F..l*F+F-1 are level l.

kind="dense" gives the multiresolution dense grid of the paper's comparison: every level is
dense, with (N_l + 1)^d rows.

The native path differentiates with respect to the table and (first order only) the points;
the reference supports any order through autograd.

Half-precision tables (`table_precision="fp16"`): the float table stays the parameter (the
optimiser's master weights, and the gradient is float); the encoding reads its values rounded
to half (round to nearest even) and computes in float. The reference rounds the table to half
and back, then runs the float reference; the native kernel reads a half copy (`half=`), widening
rows on load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ngpkit.errors import NgpError
from ngpkit.ops.backend import use_native
from ngpkit.ops.rounding import round_values

PRIMES = (1, 2654435761, 805459861)
_MAX_LEVEL_ENTRIES = 2**31 - 1  # the kernel indexes within a level in 32 bits


@dataclass(frozen=True)
class HashGridMeta:
    """Static description of a multiresolution grid: everything but the table values."""

    dim: int
    n_levels: int
    n_features: int
    log2_T: int
    resolutions: tuple[int, ...]  # N_l: cells per axis (vertices 0..N_l)
    offsets: tuple[int, ...]  # first table row of each level, plus the total at the end
    dense: tuple[bool, ...]  # level indexed densely (True) or hashed (False)
    kind: str = "hash"

    @staticmethod
    def create(
        dim: int = 3,
        n_levels: int = 16,
        n_features: int = 2,
        log2_T: int = 19,
        n_min: int = 16,
        n_max: int = 2048,
        kind: str = "hash",
    ) -> HashGridMeta:
        """Resolutions, dense flags and table offsets for the given hyper-parameters."""
        if dim not in (2, 3):
            raise NgpError(f"hash grid: dim must be 2 or 3, got {dim}")
        if kind not in ("hash", "dense"):
            raise NgpError(f"hash grid: kind must be 'hash' or 'dense', got '{kind}'")
        if n_levels < 1 or n_features < 1:
            raise NgpError(f"hash grid: n_levels and n_features must be >= 1, got {n_levels} and {n_features}")
        if not 1 <= log2_T <= 30:
            raise NgpError(f"hash grid: log2_T must lie in 1..30, got {log2_T}")
        if n_min < 1 or n_max < n_min:
            raise NgpError(f"hash grid: need 1 <= n_min <= n_max, got n_min={n_min}, n_max={n_max}")
        resolutions = level_resolutions(n_levels, n_min, n_max)
        table_size = 2**log2_T
        offsets = [0]
        dense = []
        for n in resolutions:
            dense_size = (n + 1) ** dim
            is_dense = kind == "dense" or dense_size <= table_size
            size = dense_size if is_dense else table_size
            if size > _MAX_LEVEL_ENTRIES:
                raise NgpError(
                    f"hash grid: a dense level of {n} cells per axis needs {size} entries (limit 2^31 - 1); "
                    "lower n_max or use kind='hash'"
                )
            dense.append(is_dense)
            offsets.append(offsets[-1] + size)
        return HashGridMeta(dim, n_levels, n_features, log2_T, tuple(resolutions), tuple(offsets), tuple(dense), kind)

    @property
    def total_entries(self) -> int:
        return self.offsets[-1]

    @property
    def output_dim(self) -> int:
        return self.n_levels * self.n_features


def level_resolutions(n_levels: int, n_min: int, n_max: int) -> list[int]:
    """N_l = floor(N_min * b^l), b = exp((ln N_max - ln N_min) / (L - 1)).

    A relative 1e-9 guards the floor against exp/log rounding, so that exact powers (for example
    N_min = 16, N_max = 256, L = 5 gives b = 2) land on their integers and N_{L-1} = N_max.
    """
    if n_levels == 1:
        return [n_min]
    b = math.exp((math.log(n_max) - math.log(n_min)) / (n_levels - 1))
    return [int(math.floor(n_min * b**level * (1 + 1e-9))) for level in range(n_levels)]


def _check(x: torch.Tensor, table: torch.Tensor, meta: HashGridMeta) -> None:
    if x.dim() != 2 or x.shape[1] != meta.dim:
        raise NgpError(f"hash_encode: points must have shape (N, {meta.dim}), got {tuple(x.shape)}")
    if table.dim() != 2 or tuple(table.shape) != (meta.total_entries, meta.n_features):
        raise NgpError(
            f"hash_encode: table must have shape ({meta.total_entries}, {meta.n_features}), got {tuple(table.shape)}"
        )
    if not table.is_floating_point():
        raise NgpError(f"hash_encode: table must be floating point, got {table.dtype}")


def clamp_unit(x: torch.Tensor) -> torch.Tensor:
    """Clamp to [0, 1] (NaN -> 0); the gradient is 1 on the closed interval (one-sided at its ends)
    and 0 outside.

    torch.clamp's gradient convention at the ends has changed between versions; this one is explicit
    and the native kernel uses the same.
    """
    return torch.where((x >= 0) & (x <= 1), x, x.detach().clamp(0, 1).nan_to_num(0.0))


def _corner_bits(dim: int, device: torch.device) -> torch.Tensor:
    """(2^d, d) int64: bit i of corner c."""
    c = torch.arange(2**dim, device=device)
    return torch.stack([(c >> i) & 1 for i in range(dim)], dim=1)


def level_corners_torch(x: torch.Tensor, meta: HashGridMeta, level: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Global table rows (N, 2^d) int64 and d-linear weights (N, 2^d) of one level (x already clamped).

    The weights stay differentiable with respect to x.
    """
    n = meta.resolutions[level]
    pos = x * n
    cell = torch.floor(pos).clamp(0, n - 1).detach()
    frac = pos - cell
    bits = _corner_bits(meta.dim, x.device)  # (C, d)
    coords = cell.long()[:, None, :] + bits[None]  # (N, C, d)
    if meta.dense[level]:
        res = n + 1
        index = coords[..., 0]
        stride = 1
        for i in range(1, meta.dim):
            stride *= res
            index = index + coords[..., i] * stride
    else:
        index = coords[..., 0] * PRIMES[0]
        for i in range(1, meta.dim):
            index = index ^ (coords[..., i] * PRIMES[i])
        index = index & (2**meta.log2_T - 1)
    weight = None
    for i in range(meta.dim):
        f = frac[:, None, i]
        w_i = torch.where(bits[None, :, i] == 1, f, 1 - f)
        weight = w_i if weight is None else weight * w_i
    return index + meta.offsets[level], weight


def hash_indices_torch(x: torch.Tensor, meta: HashGridMeta) -> tuple[torch.Tensor, torch.Tensor]:
    """All levels: table rows (N, L, 2^d) int64 and weights (N, L, 2^d), for points x (N, d)."""
    x = clamp_unit(x)
    pairs = [level_corners_torch(x, meta, level) for level in range(meta.n_levels)]
    return torch.stack([p[0] for p in pairs], 1), torch.stack([p[1] for p in pairs], 1)


def hash_encode_torch(x: torch.Tensor, table: torch.Tensor, meta: HashGridMeta,
                      table_precision: str = "fp32") -> torch.Tensor:
    """Pure-PyTorch reference: (N, d) points -> (N, L*F) features, autograd through the gathers.
    table_precision "fp16": the table's values are read rounded to half."""
    _check(x, table, meta)
    if table_precision == "fp16":
        table = round_values(table, torch.float16)
    elif table_precision != "fp32":
        raise NgpError(f"hash_encode: table_precision must be 'fp32' or 'fp16', got {table_precision!r}")
    x = clamp_unit(x.to(table.dtype))
    outs = []
    for level in range(meta.n_levels):
        index, weight = level_corners_torch(x, meta, level)
        feats = table.index_select(0, index.reshape(-1)).reshape(*index.shape, meta.n_features)
        outs.append((feats * weight[..., None]).sum(1))
    return torch.cat(outs, 1)


def _native_args(meta: HashGridMeta) -> tuple[list[int], list[int], list[int], int]:
    return list(meta.resolutions), list(meta.offsets), [int(d) for d in meta.dense], meta.log2_T


class _HashEncodeNative(torch.autograd.Function):
    """Native forward/backward; first-order gradients for the table and the points. `half`: a
    float16 copy of a float32 table, whose values the encoding reads (the gradient is the table's).
    `precomputed`: the forward's output, already computed (see `hash_encode`)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, table: torch.Tensor, meta: HashGridMeta,
                half: torch.Tensor | None = None, precomputed: torch.Tensor | None = None) -> torch.Tensor:
        from ngpkit.ops.native import load

        ctx.meta = meta
        read = table if half is None else half
        ctx.save_for_backward(x, table, read)
        if precomputed is not None:
            return precomputed
        return load("hashgrid").forward(x, read, *_native_args(meta), torch.get_num_threads())

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        from ngpkit.ops.native import load

        ext = load("hashgrid")
        x, table, read = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        args = _native_args(ctx.meta)
        threads = torch.get_num_threads()
        grad_x = ext.backward_x(grad_out, x, read, *args, threads) if ctx.needs_input_grad[0] else None
        grad_table = ext.backward_table(grad_out, x, table, *args, threads) if ctx.needs_input_grad[1] else None
        return grad_x, grad_table, None, None, None


def new_table(meta: HashGridMeta, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """An uninitialised (total_entries, F) CPU table.

    Where the native kernel is in use its storage is advised to transparent huge pages before
    the first touch: hashed levels are accessed at random and with 4 KiB pages the TLB misses
    cost about a quarter of the encoding time.
    """
    table = torch.empty(meta.total_entries, meta.n_features, dtype=dtype)
    if use_native("hashgrid", table):
        from ngpkit.ops.native import load

        load("hashgrid").advise_hugepages(table)
    return table


def hash_encode(x: torch.Tensor, table: torch.Tensor, meta: HashGridMeta,
                half: torch.Tensor | None = None, precomputed: torch.Tensor | None = None) -> torch.Tensor:
    """Encode points x (N, d) in [0, 1]^d (clamped) with the grid `table` (E, F) -> (N, L*F).

    Differentiable with respect to the table and x. The native kernel (CPU, float32/float64)
    gives first-order gradients only; use backend 'torch' for second-order terms (for example an
    eikonal loss). Other dtypes and devices use the reference.
    `half`: the table rounded to float16 (`table.half()`, kept current by the caller): the
    encoding reads these values (float32 tables only) and the gradient is still the table's.
    `precomputed` (N, L*F): this call's output as computed earlier (without gradients, from the
    same x and table values): the native path returns it instead of encoding again and
    differentiates as usual; the reference encodes again (the same values), as it must to
    differentiate.
    """
    _check(x, table, meta)
    x = x.to(table.dtype)
    if precomputed is not None and precomputed.shape != (x.shape[0], meta.output_dim):
        raise NgpError(f"hash_encode: precomputed must be ({x.shape[0]}, {meta.output_dim}), "
                       f"got {tuple(precomputed.shape)}")
    if half is not None and (table.dtype != torch.float32 or half.dtype != torch.float16 or half.shape != table.shape):
        raise NgpError("hash_encode: half must be a float16 copy of a float32 table")
    if encodes_natively(x, table):
        return _HashEncodeNative.apply(x.contiguous(), table.contiguous(), meta,
                                       None if half is None else half.contiguous(), precomputed)
    return hash_encode_torch(x, table, meta, "fp32" if half is None else "fp16")


def encodes_natively(x: torch.Tensor, table: torch.Tensor) -> bool:
    """Whether `hash_encode` runs the native kernel for these points and table (else the
    reference): where the native op is in use and the table is float32 or float64."""
    return use_native("hashgrid", x, table) and table.dtype in (torch.float32, torch.float64)
