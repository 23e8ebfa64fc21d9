"""`RenderOutput`, the one type of a volume render's per-ray results (docs/design.md, "Glossary").

It is defined at the bottom of the stack because the compositing kernels return it; samplers,
renderers and tasks import it from `ngpkit.volume`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """Per-ray results: `rgb` (R, 3) (background included where the renderer composites one),
    `depth` (R,) the expected termination distance sum_i w_i t_i in the ray's parameter (not
    divided by the opacity), `opacity` (R,) sum_i w_i. Where the caller needs them: `weights`,
    per sample ((S,) packed, (R, K) dense; for losses such as distortion), `n_samples` the samples
    the field evaluated, `sigmas` (S,) the field's densities with their gradients."""

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor | None = None
    n_samples: int | None = None
    sigmas: torch.Tensor | None = None
