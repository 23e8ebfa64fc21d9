"""LLFF forward-facing captures: poses_bounds.npy + images/, images_4/, images_8/ ...

poses_bounds.npy is N x 17: a 3x5 matrix per view, [R | t | hwf] with the rotation columns in
(down, right, back) order and hwf = (height, width, focal) of the full-resolution images, then the
near and far depth bounds. Images are matched to poses by sorted file name.

What this reader does, following the NeRF paper's LLFF loader:
- axes: (down, right, back) -> OpenGL (right, up, back), i.e. new columns [col1, -col0, col2];
- folder: for --downscale K the images_F folder with the largest F dividing K (images/ is F = 1),
  area-downscaled by the remaining K / F; the focal length is hwf's scaled by the actual image
  width / W (and height / H for fy), principal point at the image centre;
- frame: the poses stay in the dataset's (COLMAP-derived) world frame, Normalization identity.
  NeRF's LLFF preprocessing (recentre on the average pose, scale the closest near bound to
  1 / 0.75, then NDC with near plane 1; meta["ndc"]) is a method's choice, made by
  `ngpkit.data.normalize.forward_facing_normalization`;
- per-view near/far are the bounds; the aabb encloses every view's frustum between them;
- views 0, 8, 16, ... are "test", the others "train".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngpkit.data.images import choose_image_folder, image_size, list_images
from ngpkit.data.scene import Scene
from ngpkit.data.views import ViewSpec, check_pose, holdout_splits, load_views
from ngpkit.errors import DatasetError

BD_FACTOR = 0.75  # NeRF's LLFF margin: the closest near bound maps to 1 / 0.75 (an NDC hint)


def llff_to_opengl(poses: np.ndarray) -> np.ndarray:
    """(N, 3, 4) [R | t] with columns (down, right, back) -> (right, up, back) camera-to-world."""
    return np.concatenate([poses[:, :, 1:2], -poses[:, :, 0:1], poses[:, :, 2:4]], axis=2)


def frustum_aabb(c2w: np.ndarray, fx, fy, cx, cy, w, h, near, far) -> np.ndarray:
    """(2, 3) box around every view's frustum between its near and far depth."""
    points = []
    for i in range(len(c2w)):
        u = np.array([0.0, w[i], 0.0, w[i]])
        v = np.array([0.0, 0.0, h[i], h[i]])
        d = np.stack([(u - cx[i]) / fx[i], -(v - cy[i]) / fy[i], -np.ones(4)], axis=1)  # z-depth 1
        d = d @ c2w[i, :3, :3].T
        for depth in (near[i], far[i]):
            points.append(c2w[i, :3, 3] + depth * d)
    pts = np.concatenate(points)
    return np.stack([pts.min(axis=0), pts.max(axis=0)]).astype(np.float32)


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3, 4) OpenGL camera-to-world, (N, 3) hwf, (N, 2) bounds, validated."""
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0:
        raise DatasetError(f"{path}: expected an N x 17 array, got shape {arr.shape}")
    arr = arr.astype(np.float64)
    raw = arr[:, :15].reshape(-1, 3, 5)
    hwf, bounds = raw[:, :, 4], arr[:, 15:17]
    c2w = llff_to_opengl(raw[:, :, :4])
    for i in range(len(arr)):
        check_pose(c2w[i], path, f"view {i}")
        if not (np.all(np.isfinite(hwf[i])) and np.all(hwf[i] > 0)):
            raise DatasetError(f"{path}: view {i}: height/width/focal must be positive, got {hwf[i].tolist()}")
        if not (np.all(np.isfinite(bounds[i])) and 0 < bounds[i, 0] < bounds[i, 1]):
            raise DatasetError(f"{path}: view {i}: near/far bounds must satisfy 0 < near < far, got {bounds[i].tolist()}")
    return c2w, hwf, bounds


def load_llff(root: Path, downscale: int = 1, strict: bool = False) -> Scene:
    """Read an LLFF capture (see the module docstring)."""
    source = root / "poses_bounds.npy"
    c2w, hwf, bounds = read_poses_bounds(source)
    n = len(c2w)
    folder, folder_factor, rest = choose_image_folder(root, downscale)
    files = list_images(folder)
    if len(files) != n:
        raise DatasetError(f"{folder}: {len(files)} images but {source.name} has {n} poses")
    img_w, img_h = image_size(files[0])

    views = [
        ViewSpec(
            name=files[i].stem,
            source=source,
            where=f"view {i}",
            rel=str(files[i].relative_to(root)),
            path=files[i],
            c2w=c2w[i],
            fx=float(hwf[i, 2] * img_w / hwf[i, 1]),
            fy=float(hwf[i, 2] * img_h / hwf[i, 0]),
            size_group=str(folder),
        )
        for i in range(n)
    ]
    views, images, cameras = load_views(views, rest, strict, str(root))
    near = bounds[:, 0].astype(np.float32)
    far = bounds[:, 1].astype(np.float32)
    cam = {k: getattr(cameras, k).double().numpy() for k in ("fx", "fy", "cx", "cy", "width", "height")}
    c2w_views = np.stack([v.c2w for v in views])
    aabb = frustum_aabb(c2w_views, cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"], near, far)
    return Scene(
        format="llff",
        root=root,
        names=[v.name for v in views],
        images=images,
        cameras=cameras,
        splits=holdout_splits(n),
        aabb=aabb,
        near=near,
        far=far,
        forward_facing=True,
        meta={
            "ndc": {"near": 1.0, "bd_factor": BD_FACTOR},
            "image_folder": folder.name,
            "folder_factor": folder_factor,
            "downscale": downscale,
        },
    )
