"""Scene normalisation: map a scene into the frame a method works in.

Every method stores the Normalization it used in its run, so evaluation on another copy of the
same scene reuses it exactly (`apply_normalization(scene, Normalization.from_dict(...))`).
"""

from __future__ import annotations

import dataclasses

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


def bounded_box(scene: Scene) -> np.ndarray:
    """(2, 3) the box a bounded method maps onto its unit cube: the aabb when the scene states
    its extent (`extent_scale`, beyond 1 reached by cascades); else the box of the training
    cameras and their frusta between near and far."""
    if scene.extent_scale is not None:
        return np.asarray(scene.aabb, dtype=np.float64)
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
