"""Per-image appearance embeddings (Instant-NGP's `n_extra_learnable_dims`, nerfacto's appearance
embedding): one learnable vector per training image, fed to the colour MLP beside the geometry
features and the view direction, so exposure, white balance and lighting that change from photo
to photo are explained by the image's vector instead of by floaters or a blurred colour.

Held-out views (and every render that is not of a training image: `ngp eval`, `ngp render`,
export, the viewer) use the mean of the training images' vectors (docs/design.md, "Evaluation
protocol"). Vectors start at zero, so an untrained embedding changes no colour.
"""

from __future__ import annotations

import torch
from torch import nn

from ngpkit.cameras.refinement import view_rows
from ngpkit.errors import NgpError

HELD_OUT = "mean of the training images' appearance embeddings"


class AppearanceEmbedding(nn.Module):
    """`n_images` learnable vectors of `dim` values; `train_views` maps scene view indices to rows."""

    def __init__(self, train_views: torch.Tensor, dim: int):
        super().__init__()
        self.dim = int(dim)
        rows = view_rows(train_views)
        self.register_buffer("rows", rows, persistent=False)
        self.codes = nn.Parameter(torch.zeros(int((rows >= 0).sum()), self.dim))

    def for_samples(self, views: torch.Tensor, ray_indices: torch.Tensor) -> torch.Tensor:
        """(n_samples, dim): each sample's ray's image's vector. A one-hot product rather than a
        gather, so that the backward pass sums in a fixed order (index backward scatters with
        atomics, and exact resume needs bit-identical sums)."""
        rows = self.for_views_rows(views)[ray_indices.to(self.rows.device)]
        return nn.functional.one_hot(rows, len(self.codes)).to(self.codes.dtype) @ self.codes

    def for_views_rows(self, views: torch.Tensor) -> torch.Tensor:
        """Rows of scene views `views` (training views only)."""
        views = views.to(self.rows.device)
        rows = self.rows[views.clamp(max=len(self.rows) - 1)]
        if bool(((views >= len(self.rows)) | (rows < 0)).any()):
            raise ValueError("appearance embedding: a view that is not a training image has no vector of its own")
        return rows

    def held_out(self, n: int) -> torch.Tensor:
        """(n, dim): the mean of the training vectors, for every view that is not a training image."""
        return self.codes.mean(dim=0, keepdim=True).expand(n, self.dim)


REAL_CAPTURE_DIM = 16  # the default size for real captures (nerfacto: 32; the colour MLP stays small)


def appearance_dim_for(kind: str, configured: int | None) -> int:
    """The embedding size: `configured`, or (None) REAL_CAPTURE_DIM for real captures
    (forward-facing and unbounded scenes) and 0 for objects on a known background."""
    if configured is not None:
        if configured < 0:
            raise NgpError(f"model.appearance_dim must be >= 0, got {configured}")
        return int(configured)
    return REAL_CAPTURE_DIM if kind in ("forward-facing", "unbounded") else 0
