"""Datasets -> Scene (cameras + uint8 images + splits + bounds): Blender, instant-ngp, LLFF, COLMAP."""

from ngpkit.data.loader import FORMATS, detect_format, load_scene
from ngpkit.data.scene import Cameras, Normalization, Scene

__all__ = ["FORMATS", "Cameras", "Normalization", "Scene", "detect_format", "load_scene"]
