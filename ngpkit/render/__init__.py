"""Rendering: pure functions from samples (densities, colours, depths) to pixels.

packed: the one renderer of marching samplers (nerfacc's shape: samples with ray indices, the
field as a callback), differentiable over given samples (`render_packed`); rounds: the march in
rounds (`RoundMarch`) that drives a marcher for training's visible samples and for inference
(`render_rounds`). The quadrature itself (weights, transmittance, compositing of dense and
packed samples) is `ngpkit.volume`, which samplers share.
"""

from ngpkit.render.packed import render_packed, sample_points
from ngpkit.render.rounds import RoundMarch, render_rounds

__all__ = ["RoundMarch", "render_packed", "render_rounds", "sample_points"]
