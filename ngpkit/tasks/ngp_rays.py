"""Where Instant-NGP marches its rays (docs/design.md, "Scene kinds in Instant-NGP"): in the
scene's own frame, or for forward-facing scenes with `rays.ndc` in NeRF's NDC mapped onto the
unit cube. A ray frame maps method-frame rays to the rays the samplers march (`MarchedRays`) and
back (points for `query`, depths for the renders), so that no sampler and no step of the task
branches on NDC.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ngpkit.cameras import generate_rays, ndc_rays, ray_aabb
from ngpkit.cameras.rays import ndc_to_distance
from ngpkit.data.scene import Scene

Box = tuple[torch.Tensor, torch.Tensor]


@dataclass
class MarchedRays:
    """Rays as the samplers march them: origins, unit directions, [t_near, t_far] inside the
    grid's box, and the directions the field's colour sees where they differ (NDC), else None."""

    origins: torch.Tensor  # (R, 3)
    dirs: torch.Tensor  # (R, 3)
    t_near: torch.Tensor  # (R,)
    t_far: torch.Tensor  # (R,)
    view_dirs: torch.Tensor | None = None  # (R, 3)

    def __len__(self) -> int:
        return int(self.origins.shape[0])

    def __iter__(self):  # (origins, dirs, t_near, t_far, view_dirs), as tuples unpack
        return iter((self.origins, self.dirs, self.t_near, self.t_far, self.view_dirs))


class SceneFrameRays:
    """Rays marched in the scene's (method) frame: clipped to the grid's box and starting no
    closer than the view's near bound (cameras inside the grid, in real captures, would otherwise
    grow floaters right in front of themselves: a 360 capture's sky rendered at a tenth of its
    near bound). Their t is a distance from the camera."""

    metric = True  # t is a distance (near-camera gradient scaling, cuts at a far bound, pose refinement)

    def __init__(self, box: Box):
        self.box = box

    def march(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor | None = None) -> MarchedRays:
        t_near, t_far, _ = ray_aabb(origins, dirs, self.box[0], self.box[1])
        if near is not None:
            t_near = torch.maximum(t_near, near.to(t_near))
        return MarchedRays(origins, dirs, t_near, t_far)

    def grid_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the points in the grid's frame, which of them lie in front of the near plane)."""
        return points, torch.ones(points.shape[0], dtype=torch.bool)

    def distance_depth(self, depth: torch.Tensor, opacity: torch.Tensor, origins: torch.Tensor,
                       dirs: torch.Tensor) -> torch.Tensor:
        """The rendered depth (sum_i w_i t_i of the marched rays) as a distance along the world rays."""
        return depth


class NdcRays:
    """NeRF's NDC of the first training camera (a forward-facing capture has one focal) mapped onto
    the unit cube: t from 0 at the near plane to the far face at infinity; the world directions
    are kept for the colour."""

    metric = False  # NDC's t is not a distance from the camera

    def __init__(self, scene: Scene, box: Box):
        self.box = box
        first = int(scene.train_indices()[0])
        self.camera = (int(scene.cameras.height[first]), int(scene.cameras.width[first]),
                       float(scene.cameras.fx[first]))
        self.extent = self._extent(scene)

    def march(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor | None = None) -> MarchedRays:
        o, d = self.cube_rays(origins, dirs)
        d = d / d.norm(dim=-1, keepdim=True)
        t_near, t_far, _ = ray_aabb(o, d, self.box[0], self.box[1])
        return MarchedRays(o, d, t_near, t_far, dirs)

    def cube_rays(self, origins: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """NDC rays (`ndc_rays`) in the unit cube: z' in [-1, 1] onto [0, 1], and x', y' in
        [-e, e] (`extent`) onto [0, 1]; the directions keep their NDC length."""
        height, width, focal = self.camera
        o, d = ndc_rays(origins, dirs, height, width, focal, near=1.0)
        scale = self._scale(o.dtype)
        return (o / scale + 1.0) / 2.0, d / scale / 2.0

    def length(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """|d| of the unit-cube NDC rays: the marched t at NDC parameter 1."""
        return self.cube_rays(origins, dirs)[1].norm(dim=-1)

    def grid_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the points in the unit cube, in front of the near plane): the NDC map (x, y, z) ->
        (a_x x / z, a_y y / z, 1 + 2 / z) over the extent onto the cube."""
        height, width, focal = self.camera
        z = points[:, 2].clamp(max=-1e-6)
        ndc = torch.stack([-focal / (0.5 * width) * points[:, 0] / z, -focal / (0.5 * height) * points[:, 1] / z,
                           1.0 + 2.0 / z], dim=-1)
        return (ndc / self._scale(ndc.dtype) + 1.0) / 2.0, points[:, 2] <= -1.0

    def distance_depth(self, depth: torch.Tensor, opacity: torch.Tensor, origins: torch.Tensor,
                       dirs: torch.Tensor) -> torch.Tensor:
        """The expected NDC parameter -> distance along the world ray (times the opacity)."""
        t_ndc = depth / opacity.clamp_min(1e-10) / self.length(origins, dirs)
        return ndc_to_distance(t_ndc, origins, dirs, near=1.0) * opacity

    def _scale(self, dtype: torch.dtype) -> torch.Tensor:
        """(e_x, e_y, 1): NDC divided by this spans [-1, 1]^3 (see `_extent`)."""
        return torch.tensor([*self.extent, 1.0], dtype=dtype)

    def _extent(self, scene: Scene) -> tuple[float, float]:
        """The NDC half-widths (x', y') that hold every training view's frustum: the NDC of the
        first camera is [-1, 1] across its own image, but cameras beside it see past its edges,
        which a cube of [-1, 1] would cut off (black corners in held-out views)."""
        idx = torch.as_tensor(scene.train_indices()).long()
        cams = scene.cameras
        height, width, focal = self.camera
        extent = [1.0, 1.0]
        for u, v in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)):  # the image corners
            origins, dirs = generate_rays(cams, idx, cams.width[idx].float() * u, cams.height[idx].float() * v)
            o, d = ndc_rays(origins.double(), dirs.double(), height, width, focal, near=1.0)
            for end in (o, o + d):  # the near plane and infinity
                extent = [max(extent[k], float(end[:, k].abs().max())) for k in range(2)]
        return (extent[0] * 1.02, extent[1] * 1.02)  # a margin of 2 %
