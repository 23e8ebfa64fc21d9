"""Multiresolution grid encodings (Instant-NGP): hashed, or dense at every level for comparison."""

from __future__ import annotations

import weakref

import torch
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook

from ngpkit.errors import NgpError
from ngpkit.ops.hashgrid import HashGridMeta, encodes_natively, hash_encode, new_table

INIT_RANGE = 1e-4  # table init U(-1e-4, 1e-4), as in the paper

_HALF_READERS: weakref.WeakSet = weakref.WeakSet()  # encodings that read a half copy of their table
_step_hook = None


def _tables_stepped(optimizer: torch.optim.Optimizer, args: tuple, kwargs: dict) -> None:
    """After any optimizer's step the half copies of the tables it updated are stale: fused Adam
    writes its parameters without bumping their version counters."""
    stepped = {id(p) for group in optimizer.param_groups for p in group["params"]}
    for encoding in list(_HALF_READERS):
        if id(encoding.table) in stepped:
            encoding._half_of = None


def _watch_steps(encoding: HashGridEncoding) -> None:
    global _step_hook
    if _step_hook is None:
        _step_hook = register_optimizer_step_post_hook(_tables_stepped)
    _HALF_READERS.add(encoding)


class HashGridEncoding(nn.Module):
    """Points in [0, 1]^dim (clamped) -> (..., n_levels * n_features) features.

    kind="hash": levels whose dense grid fits in 2^log2_T entries are dense, the rest hashed;
    kind="dense": every level is a dense grid (the paper's multiresolution dense baseline).
    The conventions (vertex placement, clamping, corner order) are documented in ngpkit.ops.hashgrid.

    table_precision="fp16": the float32 table stays the parameter (what the optimiser updates and
    checkpoints save); the encoding reads a float16 copy of it, made again after every optimizer
    step that updated the table (a post-step hook on all optimizers) and whenever its version
    counter or storage changed (in-place edits, load_state_dict), so training, resumed training
    and inference from a saved run all read the same rounding of the same values.
    """

    def __init__(
        self,
        dim: int = 3,
        n_levels: int = 16,
        n_features: int = 2,
        log2_T: int = 19,
        n_min: int = 16,
        n_max: int = 2048,
        kind: str = "hash",
        table_precision: str = "fp32",
    ) -> None:
        super().__init__()
        if table_precision not in ("fp32", "fp16"):
            raise NgpError(f"{type(self).__name__}: table_precision must be 'fp32' or 'fp16', got {table_precision!r}")
        self.meta = HashGridMeta.create(dim, n_levels, n_features, log2_T, n_min, n_max, kind)
        self.table_precision = table_precision
        self._half: torch.Tensor | None = None
        self._half_of: tuple | None = None  # (storage, version) of the table the half copy was made from
        if table_precision == "fp16":
            _watch_steps(self)
        self.n_min = n_min
        self.n_max = n_max
        self.table = nn.Parameter(new_table(self.meta))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        with torch.no_grad():
            self.table.uniform_(-INIT_RANGE, INIT_RANGE)

    @property
    def dim(self) -> int:
        return self.meta.dim

    @property
    def output_dim(self) -> int:
        return self.meta.output_dim

    def forward(self, x: torch.Tensor, precomputed: torch.Tensor | None = None) -> torch.Tensor:
        """`precomputed`: this call's output, computed earlier without gradients (`hash_encode`)."""
        if x.shape[-1] != self.meta.dim:
            raise NgpError(f"{type(self).__name__}: points must end in dimension {self.meta.dim}, got {tuple(x.shape)}")
        lead = x.shape[:-1]
        out = hash_encode(x.reshape(-1, self.meta.dim), self.table, self.meta, self.half_table(),
                          None if precomputed is None else precomputed.reshape(-1, self.output_dim))
        return out.reshape(*lead, self.output_dim)

    def skips_precomputed_forward(self) -> bool:
        """Whether a `precomputed` output saves the forward (the native kernel runs this table);
        the reference encodes again."""
        return encodes_natively(self.table.new_empty(0, self.meta.dim), self.table)

    def half_table(self) -> torch.Tensor | None:
        """The float16 copy the encoding reads (None for float32 tables), current with the table."""
        if self.table_precision != "fp16":
            return None
        table = self.table
        source = (table.data_ptr(), table.device, table._version)
        if self._half is None or self._half_of != source or self._half.device != table.device:
            with torch.no_grad():
                if self._half is None or self._half.device != table.device:
                    self._half = new_table(self.meta, torch.float16) if table.device.type == "cpu" else \
                        torch.empty_like(table, dtype=torch.float16)
                self._half.copy_(table)
            self._half_of = source
        return self._half

    def extra_repr(self) -> str:
        m = self.meta
        return (
            f"dim={m.dim}, kind={m.kind}, table_precision={self.table_precision}, levels={m.n_levels}, features={m.n_features}, log2_T={m.log2_T}, "
            f"resolutions={m.resolutions[0]}..{m.resolutions[-1]}, dense_levels={sum(m.dense)}, "
            f"entries={m.total_entries}"
        )


class DenseGridEncoding(HashGridEncoding):
    """Multiresolution dense grid: every level stores all (N_l + 1)^dim vertices, no hashing."""

    def __init__(
        self,
        dim: int = 3,
        n_levels: int = 8,
        n_features: int = 2,
        n_min: int = 16,
        n_max: int = 128,
    ) -> None:
        super().__init__(dim, n_levels, n_features, log2_T=30, n_min=n_min, n_max=n_max, kind="dense")
