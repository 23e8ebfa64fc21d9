"""`render_rounds` for the Instant-NGP field through an occupancy grid, in one native call
(`ngpkit.ops.grid_render`): given the same arguments, the same rounds, samples and pixels as
`render_rounds` over the field's halves (tests/test_fused_rounds.py), without the Python between
the kernels (its default rounds are smaller: `render_rounds_fused`). Fields or
settings the native renderer does not cover (other encodings, contraction, half-precision tables
or MLPs, CUDA) go through `render_rounds`: `renders_fused` says which."""

from __future__ import annotations

import torch

from ngpkit.encodings.hashgrid import HashGridEncoding
from ngpkit.fields.ngp import NgpField
from ngpkit.ops.backend import use_native
from ngpkit.ops.grid_render import HashField, render_grid_rounds
from ngpkit.ops.raymarch import GridMarch
from ngpkit.render.packed import with_background
from ngpkit.render.shading import check_appearance
from ngpkit.volume import TRANSMITTANCE_CUTOFF, RenderOutput

MAX_APPEARANCE_DIM = 64  # csrc/grid_render.cpp's per-ray input: 16 SH values and at most this many


def renders_fused(field: NgpField) -> bool:
    """Whether `render_rounds_fused` renders this field: a float32 hash or dense grid read as
    stored, float32 MLPs, no contraction, at most 64 appearance values, on the CPU where the
    native kernels built."""
    encoding = field.encoding
    if not isinstance(encoding, HashGridEncoding) or field.contracted or encoding.table_precision != "fp32":
        return False
    if field.appearance_dim > MAX_APPEARANCE_DIM:
        return False
    weights = [*field.density_mlp.weights, *field.color_mlp.weights]
    if encoding.table.dtype != torch.float32 or any(w.dtype != torch.float32 for w in weights):
        return False
    if field.density_mlp.precision != "fp32" or field.color_mlp.precision != "fp32":
        return False
    return use_native("grid_render", encoding.table, *weights)


@torch.no_grad()
def render_rounds_fused(field: NgpField, march: GridMarch, origins: torch.Tensor, dirs: torch.Tensor,
                        t_near: torch.Tensor | float, t_far: torch.Tensor | float, *,
                        background: torch.Tensor | None = None, appearance: torch.Tensor | None = None,
                        samples_per_round: int = 1 << 19, max_steps_per_round: int = 4,
                        max_samples_per_ray: int = 1024, transmittance_threshold: float = TRANSMITTANCE_CUTOFF,
                        alpha_threshold: float = 0.0, view_dirs: torch.Tensor | None = None,
                        box: torch.Tensor | None = None) -> RenderOutput:
    """`render_rounds(SplitField of field, the march of `march`, ...)` with the same arguments
    (`appearance`: the one vector every sample sees, with embeddings) in one native call, for a
    field that `renders_fused`; with `box` ([[min x,y,z],[max x,y,z]]) the rays are first cut to
    it (`ray_aabb`'s cut: the occupied cells' box, rays that miss it march nothing). Its rounds are smaller by default than `render_rounds`' (at most 4
    samples per ray, 2^19 a round, instead of 16 and 2^18): without Python between them a round
    costs little, and an 800x800 lego frame marches 3.51 M samples instead of 4.35 M."""
    if not renders_fused(field):
        raise ValueError("render_rounds_fused: this field is rendered by render_rounds (see renders_fused)")
    check_appearance("render_rounds_fused", field, appearance)
    n_rays = origins.shape[0]
    t_near = torch.as_tensor(t_near, dtype=torch.float32).expand(n_rays)
    t_far = torch.as_tensor(t_far, dtype=torch.float32).expand(n_rays)
    color_mlp = field.color_mlp
    w0 = color_mlp.weights[0]
    width = w0.shape[1] - 16 - field.appearance_dim  # the geometry features' columns
    hashed = HashField(field.domain_scale, field.encoding.table, field.encoding.meta, list(field.density_mlp.weights),
                       field.density_mlp.output_activation, [w0[:, :width], *color_mlp.weights[1:]],
                       color_mlp.output_activation, w0[:, width:], appearance)
    out = render_grid_rounds(
        origins, dirs, t_near, t_far, march, hashed, box=box, view_dirs=view_dirs, samples_per_round=samples_per_round,
        max_steps_per_round=max_steps_per_round, max_samples_per_ray=max_samples_per_ray,
        transmittance_threshold=transmittance_threshold, alpha_threshold=alpha_threshold)
    opacity = 1.0 - out.transmittance
    return RenderOutput(rgb=with_background(out.rgb, opacity, background), depth=out.depth, opacity=opacity,
                        n_samples=out.shaded)
