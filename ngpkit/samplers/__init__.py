"""Samplers: rays -> packed samples (occupancy-grid marching; stratified and PDF sampling)."""

from ngpkit.samplers.occupancy import OccupancyGrid, pack_bits

__all__ = ["OccupancyGrid", "pack_bits"]
