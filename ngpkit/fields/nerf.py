"""The paper-faithful NeRF MLP (Mildenhall et al. 2020, Fig. 7 of the supplement).

Trunk: ``depth`` fully connected ReLU layers of ``width`` on gamma(x); after the layers listed in
``skip`` (0-based, default (4,): the fifth layer's activation, as the paper says and as
``skips=[4]`` in the original code) the encoded input is concatenated to the activation, so the
next layer (the sixth by default) takes ``width + dim(gamma(x))`` inputs. With view directions:
sigma = act(Linear(width -> 1)) after the trunk, a 256-d feature (Linear, no activation) is
concatenated with gamma(d) and passed through one ReLU layer of width/2 (128) to RGB (sigmoid).
Without view directions (the "no VD" ablation) one Linear(width -> 4) gives RGB and sigma
from the trunk directly and the directions are ignored.

Density activation: ReLU as in the paper and its code (``sigma_activation="relu"``);
``"softplus"`` is offered because a ReLU can die at initialisation on some scenes.
Initialisation follows the official TensorFlow code (Keras Dense default): Glorot-uniform
weights, zero biases. Points are used as given (the task normalises them); directions are
normalised to unit length here, as the original code does before encoding them.

``compute_dtype=torch.bfloat16`` runs every layer in bfloat16 (the encodings are computed in
fp32 and rounded once; weights stay fp32 and are rounded per call, so the optimizer keeps fp32
master weights; outputs are in the points' dtype). Unlike autocast, activations and the skip concatenation stay
bf16 between layers, which roughly halves the time of a step on CPUs with AMX.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ngpkit.encodings.frequency import FrequencyEncoding


def _linear(n_in: int, n_out: int) -> nn.Linear:
    layer = nn.Linear(n_in, n_out)
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class NeRFField(nn.Module):
    """points (N, 3), dirs (N, 3) -> (sigma (N,), rgb (N, 3))."""

    def __init__(
        self,
        pos_freqs: int = 10,
        dir_freqs: int = 4,
        depth: int = 8,
        width: int = 256,
        skip: Sequence[int] = (4,),
        use_viewdirs: bool = True,
        pos_include_input: bool = True,
        dir_include_input: bool = True,
        sigma_activation: str = "relu",
        encoding_scale: float = math.pi,
        compute_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if depth < 1 or width < 2:
            raise ValueError(f"NeRFField: need depth >= 1 and width >= 2, got depth={depth}, width={width}")
        skip = tuple(int(s) for s in skip)
        if any(s < 0 or s >= depth - 1 for s in skip):
            raise ValueError(f"NeRFField: skip indices must lie in [0, depth - 2] = [0, {depth - 2}], got {skip}")
        if sigma_activation not in ("relu", "softplus"):
            raise ValueError(f"NeRFField: sigma_activation must be 'relu' or 'softplus', got {sigma_activation!r}")
        self.depth, self.width, self.skip = depth, width, skip
        self.use_viewdirs = use_viewdirs
        self.sigma_activation = sigma_activation
        self.compute_dtype = compute_dtype

        self.pos_encoding = FrequencyEncoding(3, pos_freqs, include_input=pos_include_input, scale=encoding_scale)
        n_pos = self.pos_encoding.output_dim
        layers = [_linear(n_pos, width)]
        for i in range(1, depth):
            layers.append(_linear(width + (n_pos if (i - 1) in skip else 0), width))
        self.trunk = nn.ModuleList(layers)

        if use_viewdirs:
            self.dir_encoding = FrequencyEncoding(3, dir_freqs, include_input=dir_include_input, scale=encoding_scale)
            self.sigma_head = _linear(width, 1)
            self.feature = _linear(width, width)
            self.view_layer = _linear(width + self.dir_encoding.output_dim, width // 2)
            self.rgb_head = _linear(width // 2, 3)
        else:
            self.dir_encoding = None
            self.output_head = _linear(width, 4)  # rgb (3) then sigma (1), as the original code

    @staticmethod
    def _dense(layer: nn.Linear, h: torch.Tensor) -> torch.Tensor:
        """layer(h) in h's dtype (a no-op cast for fp32)."""
        return F.linear(h, layer.weight.to(h.dtype), layer.bias.to(h.dtype))

    def trunk_features(self, points: torch.Tensor) -> torch.Tensor:
        """gamma(x) through the ReLU trunk (with the skip concatenations) -> (N, width), in compute_dtype
        (None: the points' dtype)."""
        enc = self.pos_encoding(points).to(self.compute_dtype or points.dtype)
        h = enc
        for i, layer in enumerate(self.trunk):
            h = F.relu(self._dense(layer, h), inplace=True)
            if i in self.skip:
                h = torch.cat([enc, h], dim=-1)
        return h

    def _activate_sigma(self, raw: torch.Tensor) -> torch.Tensor:
        return F.relu(raw) if self.sigma_activation == "relu" else F.softplus(raw)

    def forward(
        self,
        points: torch.Tensor,
        dirs: torch.Tensor | None = None,
        sigma_noise_std: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Density and colour at ``points``.

        ``sigma_noise_std`` adds N(0, std^2) noise to the raw density before the activation, the
        regulariser the original code uses during training on real forward-facing scenes.
        """
        if points.shape[-1] != 3:
            raise ValueError(f"NeRFField: points must be (..., 3), got {tuple(points.shape)}")
        h = self.trunk_features(points)
        if self.use_viewdirs:
            if dirs is None:
                raise ValueError("NeRFField: this field uses view directions; pass dirs (..., 3)")
            if dirs.shape != points.shape:
                raise ValueError(f"NeRFField: dirs shape {tuple(dirs.shape)} != points shape {tuple(points.shape)}")
            raw_sigma = self._dense(self.sigma_head, h)[..., 0].to(points.dtype)
            unit = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True).clamp_min(1e-12)
            hv = torch.cat([self._dense(self.feature, h), self.dir_encoding(unit).to(h.dtype)], dim=-1)
            rgb = torch.sigmoid(self._dense(self.rgb_head, F.relu(self._dense(self.view_layer, hv), inplace=True)).to(points.dtype))
        else:
            out = self._dense(self.output_head, h).to(points.dtype)
            rgb, raw_sigma = torch.sigmoid(out[..., :3]), out[..., 3]
        if sigma_noise_std > 0.0:
            noise = torch.randn(raw_sigma.shape, generator=generator, device=raw_sigma.device, dtype=raw_sigma.dtype)
            raw_sigma = raw_sigma + sigma_noise_std * noise
        return self._activate_sigma(raw_sigma), rgb

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """Density only (for meshing / occupancy); skips the colour branch."""
        h = self.trunk_features(points)
        raw = self._dense(self.sigma_head, h)[..., 0] if self.use_viewdirs else self._dense(self.output_head, h)[..., 3]
        return self._activate_sigma(raw.to(points.dtype))
