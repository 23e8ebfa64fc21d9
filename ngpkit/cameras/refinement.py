"""Camera pose refinement: a learned SE(3) correction per training image (nerfacto's camera
optimiser, "SO3xR3").

Poses from structure from motion are off by a fraction of a degree and a fraction of a percent of
the scene; a radiance field fits such a view with blur or with floaters of its own. Each training
image gets six parameters, a rotation vector w and a translation u (zero at the start, so an
untrained correction changes nothing), applied to its rays in the world frame as nerfstudio does:
origin o -> o + u, direction d -> exp([w]x) d (a rotation about the camera's centre). Held-out
views are rendered with their given poses, as peers score them (docs/design.md, "Evaluation
protocol").
"""

from __future__ import annotations

import torch
from torch import nn

SMALL_ANGLE2 = 1e-8  # below this squared angle, exp's coefficients come from their Taylor series


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices [w]x of vectors w (..., 3)."""
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*w.shape[:-1], 3, 3)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors w (..., 3) by Rodrigues' formula
    R = I + A [w]x + B [w]x^2, A = sin(t)/t, B = (1 - cos(t))/t^2, t = |w|; differentiable at w = 0."""
    theta2 = (w * w).sum(-1)
    small = theta2 < SMALL_ANGLE2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))  # no NaN gradient at 0
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    k = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def view_rows(train_views: torch.Tensor) -> torch.Tensor:
    """The row of each scene view among `train_views` (-1 for views that are not among them), for
    tables of one learned entry per training image."""
    train_views = torch.as_tensor(train_views, dtype=torch.int64).reshape(-1)
    rows = torch.full((int(train_views.max()) + 1 if train_views.numel() else 0,), -1, dtype=torch.int64)
    rows[train_views] = torch.arange(train_views.numel())
    return rows


class PoseRefinement(nn.Module):
    """One (rotation vector, translation) per training image; `train_views` maps scene view
    indices to rows (every other view keeps its given pose)."""

    def __init__(self, train_views: torch.Tensor):
        super().__init__()
        rows = view_rows(train_views)
        self.register_buffer("rows", rows, persistent=False)
        self.delta = nn.Parameter(torch.zeros(int((rows >= 0).sum()), 6))  # (w, u) per training image

    def rows_of(self, views: torch.Tensor) -> torch.Tensor:
        """Rows of scene views `views`; -1 for views that are not training images."""
        views = views.to(self.rows.device)
        inside = views < len(self.rows)
        return torch.where(inside, self.rows[views.clamp(max=max(len(self.rows) - 1, 0))], -1)

    def forward(self, views: torch.Tensor, origins: torch.Tensor,
                dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(corrected origins, corrected directions) of rays [R, 3] from scene views `views` [R];
        rays of views without a correction are returned as they are. Unit directions stay unit."""
        rows = self.rows_of(views)
        known = (rows >= 0).to(self.delta.dtype)[:, None]
        # a one-hot product rather than a gather: its backward sums in a fixed order (bit-identical resume)
        pick = nn.functional.one_hot(rows.clamp_min(0), len(self.delta)).to(self.delta.dtype) * known
        delta = pick @ self.delta
        rotation = so3_exp(delta[:, :3]).to(dirs.dtype)
        return origins + delta[:, 3:].to(origins.dtype), (rotation @ dirs[:, :, None])[:, :, 0]

    def penalty(self, rotation_l2: float, translation_l2: float) -> torch.Tensor:
        """rotation_l2 * mean |w|^2 + translation_l2 * mean |u|^2 (nerfstudio's pull towards the given
        poses, so that the corrections do not drift with the scene)."""
        return rotation_l2 * self.delta[:, :3].square().sum(-1).mean() + \
            translation_l2 * self.delta[:, 3:].square().sum(-1).mean()

    def magnitudes(self) -> tuple[float, float]:
        """(mean rotation in degrees, mean translation) of the corrections."""
        with torch.no_grad():
            if not len(self.delta):
                return 0.0, 0.0
            degrees = torch.rad2deg(self.delta[:, :3].norm(dim=-1)).mean()
            return float(degrees), float(self.delta[:, 3:].norm(dim=-1).mean())


def corrected_c2w(c2w: torch.Tensor, train_views: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Camera-to-world poses (N, 4, 4) with the corrections `delta` (one (w, u) row per view of
    `train_views`, as `PoseRefinement.delta` holds them) applied as `PoseRefinement.forward`
    applies them to rays: rotation exp([w]x) R about the camera's centre, centre t + u; the other
    views as given. In the frame the rays were corrected in (the method's)."""
    out = c2w.clone()
    views = torch.as_tensor(train_views, dtype=torch.int64).reshape(-1)
    delta = delta.detach().to(c2w.dtype)
    out[views, :3, :3] = so3_exp(delta[:, :3]) @ c2w[views, :3, :3]
    out[views, :3, 3] = c2w[views, :3, 3] + delta[:, 3:]
    return out
