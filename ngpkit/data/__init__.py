"""Datasets -> Scene: cameras, uint8 images, splits, bounds and what the scene is (kind,
background, region of interest, normalisation). Readers are registered in `ngpkit.data.formats`."""

from ngpkit.data.formats import detect_format, format_names, load_scene
from ngpkit.data.scene import SCENE_KINDS, Scene

__all__ = ["SCENE_KINDS", "Scene", "detect_format", "format_names", "load_scene"]
