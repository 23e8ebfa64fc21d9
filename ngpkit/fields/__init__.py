"""Fields: points (+ directions) -> density, colour, sdf or rgb. Fields never see rays."""

from ngpkit.fields.nerf import NeRFField

__all__ = ["NeRFField"]
