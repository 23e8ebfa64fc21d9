"""ngpkit: neural graphics primitives (NeRF, Instant-NGP, image and SDF fitting) in PyTorch."""

__version__ = "0.1.0"
