"""Rendering: pure functions from samples (densities, colours, depths) to pixels.

dense: (R, S) samples per ray (NeRF's stratified / hierarchical sampling); `composite` here is the
dense one. packed: variable-length samples from a marching sampler, the field as a callback.
"""

from ngpkit.render.dense import composite, render_weights, sample_deltas
from ngpkit.render.packed import Rendered, render_packed, render_rounds, sample_points

__all__ = [
    "composite",
    "render_weights",
    "sample_deltas",
    "Rendered",
    "render_packed",
    "render_rounds",
    "sample_points",
]
