"""Cameras: the `Cameras` type, lens models, rays, pose utilities, the training-camera rig and
camera paths. Used by data, tasks, export and the viewer; it imports none of them."""

from ngpkit.cameras.poses import OrbitBasis, attention_center, average_pose, focus_depth, look_at, mean_up
from ngpkit.cameras.rays import (
    all_pixel_rays,
    focal_from_fov,
    fov_from_focal,
    frustum_box,
    generate_rays,
    image_pixels,
    ndc_rays,
    ndc_to_distance,
    pixel_directions_camera,
    project_points,
    ray_aabb,
)
from ngpkit.cameras.rig import CameraRig
from ngpkit.cameras.transform import Normalization
from ngpkit.cameras.types import DIST_NAMES, MODEL_NAMES, OPENCV, OPENCV_FISHEYE, PINHOLE, Cameras

__all__ = [
    "DIST_NAMES", "MODEL_NAMES", "OPENCV", "OPENCV_FISHEYE", "PINHOLE",
    "CameraRig", "Cameras", "Normalization", "OrbitBasis",
    "all_pixel_rays", "attention_center", "average_pose", "focal_from_fov", "focus_depth", "fov_from_focal",
    "frustum_box", "generate_rays", "image_pixels", "look_at", "mean_up", "ndc_rays", "ndc_to_distance",
    "pixel_directions_camera", "project_points", "ray_aabb",
]  # fmt: skip
