"""Rendering: pure functions from samples (densities, colours, depths) to pixels."""

from ngpkit.render.dense import composite, render_weights, sample_deltas

__all__ = ["composite", "render_weights", "sample_deltas"]
