"""The Instant-NGP radiance field (Müller et al. 2022, §5.4; docs/design.md, "Instant-NGP").

Points in the unit cube [0, 1]^3 -> position encoding (hash grid by default) -> density MLP
(one hidden layer of 64, 16 outputs; the first is log-density, activated with a truncated exp)
-> [16 geometry features, 16 spherical-harmonics values of the direction, and optionally an
appearance vector per sample's image (`ngpkit.fields.appearance`)] -> colour MLP (two hidden
layers of 64) -> RGB (sigmoid). MLPs have no biases, as tiny-cuda-nn's. Fields see points only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ngpkit.encodings.frequency import FrequencyEncoding
from ngpkit.encodings.hashgrid import HashGridEncoding
from ngpkit.encodings.sh import sh_encode
from ngpkit.ops.mlp import fused_mlp, runs_natively

TRUNC_EXP_MAX = 30.0  # exp(30) = 1.1e13: opaque over any interval longer than 1e-11
TRUNC_EXP_GRAD_MAX = 15.0


class TruncExp(torch.autograd.Function):
    """exp(min(x, 30)) whose gradient is exp(min(x, 15)): clamped at exp(15) as in the official
    Instant-NGP code, so one bad step cannot explode. The forward cap is far above what a trained
    field reaches (lego and fern stay below exp(13.5), a 1920x1080 capture below exp(21) where
    rendered); it stops a runaway that once drove a capture's densities past 1e30, then to inf
    and NaN (seen where a proposal histogram's quantiles meet, in near-zero intervals: where the
    step-by-step trace found it, not a proven mechanism)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=TRUNC_EXP_MAX))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(max=TRUNC_EXP_GRAD_MAX))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return TruncExp.apply(x)


class MLP(nn.Module):
    """A bias-free MLP with ReLU hidden layers, evaluated by the fused op where it is available."""

    def __init__(self, in_dim: int, hidden: int, n_hidden: int, out_dim: int, output_activation: str = "none"):
        super().__init__()
        dims = [in_dim] + [hidden] * n_hidden + [out_dim]
        self.weights = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            w = torch.empty(b, a)
            nn.init.kaiming_uniform_(w, a=math.sqrt(5))  # nn.Linear's default init
            self.weights.append(nn.Parameter(w))
        self.output_activation = output_activation
        self.precision = "fp32"

    def forward(self, x: torch.Tensor, precomputed: torch.Tensor | None = None) -> torch.Tensor:
        """`precomputed`: this call's output, computed earlier without gradients (`fused_mlp`)."""
        return fused_mlp(x, list(self.weights), hidden_activation="relu",
                         output_activation=self.output_activation, precision=self.precision, precomputed=precomputed)

    def skips_precomputed_forward(self) -> bool:
        """Whether a `precomputed` output saves the forward (the native kernel runs these weights)."""
        weights = list(self.weights)
        return runs_natively(weights[0].new_empty(0, weights[0].shape[1]), weights, self.precision)

    def forward_grouped(self, x: torch.Tensor, group_input: torch.Tensor,
                        group_index: torch.Tensor | None = None) -> torch.Tensor:
        """The MLP of the rows [x_i | group_input[i // (N / G)]] (x (N, A), group_input (G, B)),
        or [x_i | group_input[group_index[i]]] with `group_index` (N,): the first layer's product
        with the columns shared by a group is computed once per group (`fused_mlp`'s group_bias)
        instead of once per row."""
        split, w0 = x.shape[1], self.weights[0]
        bias = group_input.to(w0.dtype) @ w0[:, split:].t()
        return fused_mlp(x, [w0[:, :split].contiguous(), *self.weights[1:]], hidden_activation="relu",
                         output_activation=self.output_activation, precision=self.precision, group_bias=bias,
                         group_index=group_index)


@dataclass
class GeometryRows:
    """The geometry half's intermediate outputs at N points (`NgpField.geometry_rows`): the
    position encoding (N, E) and the density MLP's output (N, F). A training step that evaluates
    the densities of every marched sample without gradients, then renders the visible ones
    differentiably, hands the visible rows to the second pass instead of encoding them twice."""

    encoded: torch.Tensor
    features: torch.Tensor

    @staticmethod
    def gather(parts: list[GeometryRows], index: torch.Tensor) -> GeometryRows:
        """The rows `index` (K,) of the parts' concatenation, without concatenating them."""
        first = parts[0]
        index = index.to(first.encoded.device)
        encoded = first.encoded.new_empty(index.shape[0], first.encoded.shape[1])
        features = first.features.new_empty(index.shape[0], first.features.shape[1])
        start = 0
        for part in parts:
            stop = start + part.encoded.shape[0]
            at = ((index >= start) & (index < stop)).nonzero().squeeze(1)
            if at.numel():
                rows = index.index_select(0, at) - start
                encoded.index_copy_(0, at, part.encoded.index_select(0, rows))
                features.index_copy_(0, at, part.features.index_select(0, rows))
            start = stop
        return GeometryRows(encoded, features)


def make_position_encoding(kind: str, n_levels: int, n_features: int, log2_T: int, n_min: int, n_max: int,
                           freq_bands: int, table_precision: str = "fp32") -> nn.Module:
    if kind in ("hash", "dense"):
        return HashGridEncoding(dim=3, n_levels=n_levels, n_features=n_features, log2_T=log2_T,
                                n_min=n_min, n_max=n_max, kind=kind, table_precision=table_precision)
    if kind == "frequency":
        return FrequencyEncoding(3, freq_bands, include_input=True)
    raise ValueError(f"unknown position encoding '{kind}' (hash, dense, frequency)")


def to_domain(x: torch.Tensor, domain_scale: float, contracted: bool = False) -> torch.Tensor:
    """Points of the box 0.5 +- 0.5 domain_scale (the outermost of `log2(domain_scale) + 1`
    occupancy cascades) onto the encoding's [0, 1]^3, as Instant-NGP encodes its whole aabb: the
    grid encodings clamp to [0, 1], so without it everything beyond the unit cube would read the
    features of the cube's faces. `contracted`: all of space through `contract` instead."""
    if contracted:
        return contract(x)
    return x if domain_scale == 1 else (x - 0.5) / domain_scale + 0.5


def contract(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's contraction of space (Barron et al. 2022, eq. 10) in the L-infinity norm
    (nerfacto's choice for grids, whose cells are cubes), about the subject's cube [0, 1]^3: with
    y = 2x - 1, y stays where max|y_i| <= 1 and becomes (2 - 1/|y|) y/|y| beyond, and y/4 + 1/2
    is encoded. The cube fills the middle half of the encoding's [0, 1]^3 unchanged; everything
    beyond it, up to infinity, the shell around it, at a resolution falling as 1/distance."""
    y = 2.0 * x - 1.0
    norm = y.abs().amax(dim=-1, keepdim=True).clamp_min(1e-12)
    y = torch.where(norm > 1.0, (2.0 - 1.0 / norm) * (y / norm), y)
    return 0.25 * y + 0.5


def domain_resolution(n_max: int, domain_scale: float, contracted: bool = False) -> int:
    """The finest encoding resolution that gives the subject's cube `n_max` cells per side: the
    cube is 1/domain_scale of the encoded box, or half of the contracted domain."""
    return int(n_max * (2 if contracted else domain_scale))


class NgpField(nn.Module):
    """density(x) and (density, rgb)(x, d) for points x in the box 0.5 +- 0.5 `domain_scale`
    ([0, 1]^3 by default), or anywhere with `contracted` (`contract`), and unit directions d.
    `table_precision`: the grid encodings' tables read in float32 or rounded to float16
    (`HashGridEncoding`); the frequency encoding has no table."""

    def __init__(self, encoding: str = "hash", n_levels: int = 16, n_features: int = 2, log2_T: int = 19,
                 n_min: int = 16, n_max: int = 2048, hidden: int = 64, density_layers: int = 1,
                 color_layers: int = 2, geo_features: int = 16, freq_bands: int = 12, appearance_dim: int = 0,
                 domain_scale: float = 1.0, contracted: bool = False, table_precision: str = "fp32"):
        super().__init__()
        self.domain_scale = float(domain_scale)
        self.contracted = bool(contracted)
        self.encoding = make_position_encoding(encoding, n_levels, n_features, log2_T, n_min, n_max, freq_bands,
                                               table_precision)
        self.frequency = encoding == "frequency"
        self.density_mlp = MLP(self.encoding.output_dim, hidden, density_layers, geo_features)
        self.appearance_dim = appearance_dim
        self.color_mlp = MLP(geo_features + 16 + appearance_dim, hidden, color_layers, 3, output_activation="sigmoid")

    def set_precision(self, precision: str) -> None:
        self.density_mlp.precision = precision
        self.color_mlp.precision = precision

    def _encode(self, x: torch.Tensor, precomputed: torch.Tensor | None = None) -> torch.Tensor:
        x = to_domain(x, self.domain_scale, self.contracted)
        # The frequency encoding expects coordinates in [-1, 1].
        return self.encoding(x * 2.0 - 1.0) if self.frequency else self.encoding(x, precomputed)

    def geometry(self, x: torch.Tensor, precomputed: GeometryRows | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(density, geometry features) at x; `precomputed`: `geometry_rows` of these points with
        the current parameters, whose outputs the forward takes instead of computing them again
        (the same values; the gradients as without)."""
        encoded = self._encode(x, None if precomputed is None else precomputed.encoded)
        h = self.density_mlp(encoded, None if precomputed is None else precomputed.features)
        return trunc_exp(h[:, 0].float()), h

    @torch.no_grad()
    def geometry_rows(self, x: torch.Tensor) -> tuple[torch.Tensor, GeometryRows | None]:
        """(density, what `geometry` can take as `precomputed` for these points, or None where the
        kernels in use would compute it again anyway): no gradients."""
        encoded = self._encode(x)
        h = self.density_mlp(encoded)
        keep = not self.frequency and self.encoding.skips_precomputed_forward() \
            and self.density_mlp.skips_precomputed_forward()
        return trunc_exp(h[:, 0].float()), GeometryRows(encoded, h) if keep else None

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self.geometry(x)[0]

    def forward(self, x: torch.Tensor, d: torch.Tensor, appearance: torch.Tensor | None = None,
                precomputed: GeometryRows | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """appearance: (N, appearance_dim) per point, required when appearance_dim > 0;
        precomputed: see `geometry`."""
        sigma, h = self.geometry(x, precomputed)
        return sigma, self.color(h, d, appearance)

    def color(self, h: torch.Tensor, d: torch.Tensor, appearance: torch.Tensor | None = None) -> torch.Tensor:
        """RGB from the geometry features `h` of `geometry` (so a renderer can shade only the
        samples that turned out visible without encoding them twice)."""
        if self.appearance_dim and (appearance is None or appearance.shape != (h.shape[0], self.appearance_dim)):
            raise ValueError(f"NgpField: expected appearance vectors ({h.shape[0]}, {self.appearance_dim}), got "
                             f"{None if appearance is None else tuple(appearance.shape)}")
        # one input buffer (features | SH | appearance), filled by slices (differentiable copies);
        # the SH values written in place where no gradient flows to the directions (the same numbers)
        width = h.shape[1]
        inp = torch.empty(h.shape[0], width + 16 + self.appearance_dim, dtype=h.dtype, device=h.device)
        inp[:, :width] = h
        if d.requires_grad and torch.is_grad_enabled():
            inp[:, width:width + 16] = sh_encode(d)
        else:
            sh_encode(d, out=inp[:, width:width + 16])
        if self.appearance_dim:
            inp[:, width + 16:] = appearance
        return self.color_mlp(inp).float()
