"""Rendering: pure functions from samples (densities, colours, depths) to pixels.

packed: the one renderer of marching samplers (nerfacc's shape: samples with ray indices, the
field as a callback), differentiable over given samples (`render_packed`) or driving a marcher
in rounds for inference (`render_rounds`). The quadrature itself (weights, transmittance,
compositing of dense and packed samples) is `ngpkit.volume`, which samplers share.
"""

from ngpkit.render.packed import Rendered, render_packed, render_rounds, sample_points

__all__ = ["Rendered", "render_packed", "render_rounds", "sample_points"]
