"""LLFF captures: poses_bounds.npy + images/, images_4/, images_8/ ... (forward-facing ones, and
360 captures stored the same way, e.g. mip-NeRF 360 and DTU: the kind comes from the cameras).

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
  1 / 0.75, then NDC with near plane 1) is a method's choice for forward-facing scenes, made by
  `ngpkit.data.normalize.forward_facing_normalization`;
- per-view near/far are the bounds; the aabb encloses every camera and its frustum between them,
  but the extent is unknown (`extent_scale` None): the bounds say how far the content reaches,
  not where a subject is, so each method bounds the scene by its kind (the frusta box of the
  training views for forward-facing captures, a cube at the subject plus cascades for 360 ones);
- kind: `ngpkit.data.kinds.detect_kind` (forward-facing when the viewing axes agree);
- views 0, 8, 16, ... are "test", the others "train".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ngpkit.cameras.rays import frustum_box
from ngpkit.data.background import default_background
from ngpkit.data.formats import DatasetFormat
from ngpkit.data.images import choose_image_folder, image_size, list_images
from ngpkit.data.kinds import detect_kind
from ngpkit.data.masks import folder_mask, load_masks, mask_folder
from ngpkit.data.scene import Scene
from ngpkit.data.views import ViewSpec, check_pose, holdout_splits, load_views
from ngpkit.errors import DatasetError

NPY_MAGIC = b"\x93NUMPY"


def llff_to_opengl(poses: np.ndarray) -> np.ndarray:
    """(N, 3, 4) [R | t] with columns (down, right, back) -> (right, up, back) camera-to-world."""
    return np.concatenate([poses[:, :, 1:2], -poses[:, :, 0:1], poses[:, :, 2:4]], axis=2)


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3, 4) OpenGL camera-to-world, (N, 3) hwf, (N, 2) bounds, validated."""
    try:
        with open(path, "rb") as f:
            magic = f.read(len(NPY_MAGIC))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if magic != NPY_MAGIC:  # np.load would try to unpickle it (and refuse with "pickled data")
        raise DatasetError(f"{path}: not a NumPy .npy file (expected an N x 17 float array written by numpy.save)")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:
        reason = "it holds Python objects, not numbers" if "pickle" in str(exc).lower() else str(exc)
        raise DatasetError(f"{path}: cannot read the array: {reason} (expected an N x 17 float array)") from None
    except (OSError, EOFError) as exc:
        raise DatasetError(f"{path}: cannot read the array: {exc} (a truncated file?)") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: expected an N x 17 float array, got {getattr(arr, 'dtype', type(arr).__name__)}")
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


def load_llff(root: Path, downscale: int = 1, strict: bool = False, allow_outside_paths: bool = False) -> Scene:
    """Read an LLFF capture (see the module docstring); its images and masks must lie inside
    `root` (not links out of it) unless `allow_outside_paths`."""
    source = root / "poses_bounds.npy"
    c2w, hwf, bounds = read_poses_bounds(source)
    n = len(c2w)
    folder, folder_factor, rest = choose_image_folder(root, downscale)
    files = list_images(folder)
    if len(files) != n:
        raise DatasetError(f"{folder}: {len(files)} images but {source.name} has {n} poses")
    img_w, img_h = image_size(files[0])
    masks_in = mask_folder(root, folder)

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
            mask_path=None if masks_in is None else folder_mask(masks_in, files[i].name),
        )
        for i in range(n)
    ]
    views, images, cameras = load_views(views, rest, strict, str(root), root, allow_outside_paths)
    near = bounds[:, 0].astype(np.float32)
    far = bounds[:, 1].astype(np.float32)
    aabb = frustum_box(cameras, near, far).astype(np.float32)
    return Scene(
        format="llff",
        root=root,
        names=[v.name for v in views],
        images=images,
        cameras=cameras,
        splits=holdout_splits(n),
        aabb=aabb,
        extent_scale=None,
        near=near,
        far=far,
        kind=detect_kind(cameras.c2w.double().numpy(), any(img.shape[-1] == 4 for img in images)),
        background=default_background(images),
        masks=load_masks(views, images),
        meta={
            "image_folder": folder.name,
            "folder_factor": folder_factor,
            "downscale": downscale,
        },
    )


FORMAT = DatasetFormat(
    name="llff",
    detect=lambda path: path.name == "poses_bounds.npy" if path.is_file() else (path / "poses_bounds.npy").is_file(),
    load=lambda path, downscale, strict, allow_outside_paths=False: load_llff(
        path.parent if path.is_file() else path, downscale, strict, allow_outside_paths),
    expects="poses_bounds.npy with images/ or images_N/",
)
