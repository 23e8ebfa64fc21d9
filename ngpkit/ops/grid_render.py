"""Inference through the occupancy grid in rounds for the Instant-NGP field, in one native call
(`csrc/grid_render.cpp`): the march, the encoding, both MLPs, the visibility test and the
compositing of every round, with no Python between them. Its reference is
`ngpkit.render.rounds.render_rounds` over the same field, whose math it performs; callers choose
between them (`ngpkit.render.fused_rounds`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ngpkit.errors import NgpError
from ngpkit.ops.hashgrid import HashGridMeta
from ngpkit.ops.raymarch import GridMarch, _f32, block_side, kernel_scales, marching_frame

OUTPUT_CODES = {"none": 0, "relu": 1, "sigmoid": 2, "exp": 3}  # csrc/mlp_common.h's activations


@dataclass(frozen=True)
class HashField:
    """The Instant-NGP field as the native renderer reads it: the encoding's table and grid, the
    density MLP's weights and output activation, the colour MLP's weights with its first layer
    cut to the geometry features' columns, that layer's columns of the direction's 16 SH values
    and the appearance vector (`direction_weights`, (hidden, 16 + A)), and that one vector (A,)."""

    domain_scale: float
    table: torch.Tensor
    grid: HashGridMeta
    density_weights: list[torch.Tensor]
    density_output: str
    color_weights: list[torch.Tensor]
    color_output: str
    direction_weights: torch.Tensor
    appearance: torch.Tensor | None = None


class GridRender(NamedTuple):
    """What `render_grid_rounds` returns: per ray, the colour (R, 3) before any background, the
    depth and the transmittance left (R,); and the samples shaded and marched."""

    rgb: torch.Tensor
    depth: torch.Tensor
    transmittance: torch.Tensor
    shaded: int
    marched: int


def render_grid_rounds(origins: torch.Tensor, dirs: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor,
                       march: GridMarch, field: HashField, *, box: torch.Tensor | None = None,
                       view_dirs: torch.Tensor | None = None, samples_per_round: int, max_steps_per_round: int,
                       max_samples_per_ray: int, transmittance_threshold: float, alpha_threshold: float) -> GridRender:
    """The render (`GridRender`) of rays o + t d from t_near to t_far (R,), first cut to `box`
    ([[min x,y,z],[max x,y,z]], the occupied cells' box, as `ray_aabb` cuts), marched in rounds
    (`render_rounds`' rule and arguments) and coloured along `view_dirs` where given, else `dirs`;
    float32 CPU tensors."""
    from ngpkit.ops.native import load

    n_rays = origins.shape[0]
    if origins.shape != (n_rays, 3) or dirs.shape != (n_rays, 3) or t_near.shape != (n_rays,) \
            or t_far.shape != (n_rays,) or (view_dirs is not None and view_dirs.shape != (n_rays, 3)):
        raise NgpError(f"render_grid_rounds: origins, dirs and view_dirs (R, 3), t_near and t_far (R,), got "
                       f"{tuple(origins.shape)}, {tuple(dirs.shape)}, "
                       f"{None if view_dirs is None else tuple(view_dirs.shape)}, {tuple(t_near.shape)}, "
                       f"{tuple(t_far.shape)}")
    if box is not None and box.shape != (2, 3):
        raise NgpError(f"render_grid_rounds: box must be [[min x,y,z],[max x,y,z]], got {tuple(box.shape)}")
    ext = load("grid_render")
    if ext is None:
        raise NgpError("render_grid_rounds: the native kernels did not build (`ngp build-kernels` says why)")
    origins, dirs, t_near, t_far = (x.detach().to(torch.float32).contiguous() for x in (origins, dirs, t_near, t_far))
    if view_dirs is not None:
        view_dirs = view_dirs.detach().to(torch.float32).contiguous()
    meta = march.meta
    min_step, max_step, cone = (float(_f32(v)) for v in (march.min_step, march.max_step, march.cone_angle))
    block_side(march.blocks, meta)
    inv_hr, dt_scale = kernel_scales(meta)
    frame = marching_frame(meta)
    grid = field.grid
    appearance = [] if field.appearance is None else [float(v) for v in field.appearance.detach().float()]
    box_values = [] if box is None else [float(v) for v in box.detach().to(torch.float32).reshape(-1)]
    rgb, depth, trans, shaded, marched = ext.render(
        origins, dirs, view_dirs, t_near, t_far, box_values, *frame, march.bits, march.blocks, meta.resolution,
        meta.n_cascades, inv_hr, dt_scale, min_step, max_step, cone, float(field.domain_scale),
        field.table.detach().contiguous(), list(grid.resolutions), list(grid.offsets), [int(d) for d in grid.dense],
        grid.log2_T, [w.detach().contiguous() for w in field.density_weights],
        [w.detach().contiguous() for w in field.color_weights], OUTPUT_CODES[field.density_output],
        OUTPUT_CODES[field.color_output], field.direction_weights.detach().to(torch.float32).contiguous(), appearance,
        int(samples_per_round), int(max_steps_per_round), int(max_samples_per_ray), float(transmittance_threshold),
        float(alpha_threshold), torch.get_num_threads(),
    )  # fmt: skip
    return GridRender(rgb, depth, trans, int(shaded), int(marched))
