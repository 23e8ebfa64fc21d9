"""Scene normalisation: map a scene into the frame a method works in.

Every method stores the Normalization it used in its run, so evaluation on another copy of the
same scene reuses it exactly (`apply_normalization(scene, Normalization.from_dict(...))`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ngpkit.cameras import Normalization, average_pose
from ngpkit.cameras.rays import frustum_box
from ngpkit.data.scene import Scene


def apply_normalization(scene: Scene, norm: Normalization) -> Scene:
    """A copy of `scene` in the normalised frame: poses, bounds and the AABB are transformed."""
    cameras = dataclasses.replace(scene.cameras, c2w=norm.apply_to_c2w(scene.cameras.c2w))
    corners = np.array(np.meshgrid(*[scene.aabb[:, k] for k in range(3)], indexing="ij")).reshape(3, -1).T
    m = norm.matrix().numpy()
    moved = corners @ m[:3, :3].T + m[:3, 3]
    aabb = np.stack([moved.min(0), moved.max(0)]).astype(np.float32)
    combined = scene.normalization.then(norm)
    return dataclasses.replace(
        scene,
        cameras=cameras,
        aabb=aabb,
        near=scene.near * norm.scale,
        far=scene.far * norm.scale,
        normalization=combined,
    )


def forward_facing_normalization(scene: Scene, bd_factor: float = 0.75) -> Normalization:
    """NeRF's LLFF preprocessing: recentre on the average pose and scale so the nearest bound is
    1 / bd_factor (the NDC near plane at 1 then lies in front of every scene point)."""
    inv = np.linalg.inv(average_pose(scene.cameras.c2w.double().numpy()))
    scale = 1.0 / (float(np.min(scene.near)) * bd_factor)
    return Normalization(
        scale=scale,
        offset=tuple(float(v) for v in inv[:3, 3] * scale),
        rotation=tuple(tuple(float(v) for v in row) for row in inv[:3, :3]),
    )


SUBJECT_FRACTION = 0.375  # half the inner cube / the cameras' distance to the centre (instant-ngp: 0.5 / 1.33)
MAX_EXTENT = 16.0  # the largest automatic aabb_scale (instant-ngp's suggestion for unbounded captures)


def surround_box(scene: Scene) -> np.ndarray:
    """(2, 3) the inner cube of a capture around a subject in real surroundings: centred where the
    training cameras look, with half side SUBJECT_FRACTION of their mean distance to it, so the
    cameras sit outside it as in instant-ngp's frame (cameras at 1.33 of a unit cube's 0.5)."""
    idx = [int(i) for i in scene.train_indices()]
    center = scene.center()
    radius = float(np.mean(np.linalg.norm(scene.cameras.c2w[idx, :3, 3].double().numpy() - center, axis=1)))
    half = SUBJECT_FRACTION * max(radius, 1e-9)
    return np.stack([center - half, center + half])


def surround_extent(scene: Scene, box: np.ndarray) -> float:
    """The aabb_scale a surround capture needs (a power of two, at most MAX_EXTENT): enough cascades
    about the inner cube `box` (2, 3) to hold the cameras and every view's far point."""
    idx = [int(i) for i in scene.train_indices()]
    c2w = scene.cameras.c2w[idx].double().numpy()
    far_points = c2w[:, :3, 3] - c2w[:, :3, 2] * np.asarray(scene.far, dtype=np.float64)[idx, None]
    points = np.concatenate([c2w[:, :3, 3], far_points])
    lo, hi = np.asarray(box, dtype=np.float64)
    reach = float(np.max(np.abs(points - (lo + hi) / 2.0) / ((hi - lo) / 2.0)))
    return float(min(MAX_EXTENT, 2.0 ** math.ceil(math.log2(max(reach, 1.0)))))


def bounded_box(scene: Scene) -> np.ndarray:
    """(2, 3) the box a bounded method maps onto its unit cube: the aabb when the scene states
    its extent (`extent_scale`, beyond 1 reached by cascades); for a subject in real surroundings
    the inner cube of `surround_box` (the rest is reached by cascades: `surround_extent`); else the
    box of the training cameras and their frusta between near and far."""
    if scene.extent_scale is not None:
        return np.asarray(scene.aabb, dtype=np.float64)
    if scene.kind == "unbounded":
        return surround_box(scene)
    idx = [int(i) for i in scene.train_indices()]
    return frustum_box(scene.cameras[idx], scene.near[idx], scene.far[idx])


def unit_cube_normalization(scene: Scene) -> Normalization:
    """Map `bounded_box(scene)`'s largest side onto [0, 1], centred at 0.5 (instant-ngp's frame).

    Blender scenes ([-1.5, 1.5]^3) become x / 3 + 0.5, as instant-ngp's 0.33 scale and 0.5 offset;
    instant-ngp scenes (already in that frame) are unchanged.
    """
    box = bounded_box(scene)
    lo, hi = box[0], box[1]
    scale = 1.0 / float(np.max(hi - lo))
    center = (lo + hi) / 2.0
    return Normalization(scale=scale, offset=tuple(float(v) for v in 0.5 - center * scale))
