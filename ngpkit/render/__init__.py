"""Rendering: pure functions from samples (densities, colours, depths) to pixels.

packed: the one renderer of marching samplers (nerfacc's shape: samples with ray indices, the
field as a callback), differentiable over given samples (`render_packed`) or driving a marcher
in rounds for inference (`render_rounds`). dense: NeRF's (R, S) samples per ray
(`composite_dense`), the same quadrature.
"""

from ngpkit.render.dense import composite_dense, render_weights, sample_deltas
from ngpkit.render.packed import Rendered, render_packed, render_rounds, sample_points

__all__ = ["Rendered", "composite_dense", "render_packed", "render_rounds", "render_weights", "sample_deltas",
           "sample_points"]
