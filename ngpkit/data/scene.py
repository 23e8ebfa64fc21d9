"""The in-memory scene type that every radiance method consumes, and what the scene IS.

A reader fills the views (cameras, uint8 images, splits, near/far) and the scene's semantics as
fields, so no method ever asks which file format a scene came from (docs/design.md, "Scenes"):

- `kind`: "object" (a subject on a known background, e.g. Blender renders), "forward-facing"
  (every camera looks the same way, LLFF) or "unbounded" (cameras around a subject in real
  surroundings); detected from the cameras where the format does not say (`ngpkit.data.kinds`);
- `background`: what transparent pixels mean ("white" | "black" | "random" | "none"; see
  `ngpkit.data.background`);
- `aabb`: the box of the region of interest in the scene frame (the object's bounds, the
  frusta of a forward-facing capture, the subject of an unbounded one), and `extent_scale`:
  everything the cameras see lies within extent_scale times that box about its centre
  (instant-ngp's aabb_scale; 1 for Blender objects and LLFF frusta), or None when the data does
  not say (a COLMAP model's points box bounds the subject, not the scene);
- `normalization`: the map from the dataset's world frame into the scene frame.

Images stay uint8 (H, W, 3 or 4) until a batch needs them, so a 200-view 800x800 scene costs
about 0.5 GB. `images` is a list of arrays, or the read-only on-disk cache of
`ngpkit.data.image_store` (a sequence of memory-mapped arrays) for captures larger than memory;
both index and iterate alike, so methods never ask which.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ngpkit.cameras import CameraRig, Cameras, Normalization, attention_center, focus_depth
from ngpkit.data.background import BACKGROUNDS, composite_image
from ngpkit.data.masks import Masks
from ngpkit.errors import DatasetError

SCENE_KINDS = ("object", "forward-facing", "unbounded")


@dataclass
class Scene:
    """Every view of a dataset with its camera, image, split, bounds and semantics."""

    format: str  # the reader that made it (for messages and `ngp data info` only)
    root: Path
    names: list[str]  # per view, e.g. "train/r_0"
    images: Sequence[np.ndarray]  # per view, uint8 (H, W, 3) or (H, W, 4): a list, or CachedImages
    cameras: Cameras
    splits: dict[str, np.ndarray]  # split name -> view indices (int64)
    aabb: np.ndarray  # (2, 3) [[min xyz], [max xyz]]: the region of interest, scene frame
    near: np.ndarray  # (N,) per-view near bound
    far: np.ndarray  # (N,) per-view far bound
    kind: str = "object"  # one of SCENE_KINDS
    background: str = "none"  # one of BACKGROUNDS
    extent_scale: float | None = 1.0  # all content within extent_scale x the aabb; None: unknown
    normalization: Normalization = field(default_factory=Normalization)
    depths: list[np.ndarray] | None = None  # optional ground-truth depth per view (float32, H x W)
    masks: Masks | None = None  # optional per-view masks: pixels left out of training and scoring
    meta: dict = field(default_factory=dict)  # reader-specific extras, shown by `ngp data info`

    def __post_init__(self) -> None:
        if self.kind not in SCENE_KINDS:
            raise DatasetError(f"{self.root}: scene kind '{self.kind}' is not one of {', '.join(SCENE_KINDS)}")
        if self.background not in BACKGROUNDS:
            raise DatasetError(f"{self.root}: background '{self.background}' is not one of {', '.join(BACKGROUNDS)}")

    def __len__(self) -> int:
        return len(self.names)

    @property
    def forward_facing(self) -> bool:
        return self.kind == "forward-facing"

    @property
    def has_alpha(self) -> bool:
        return any(img.shape[-1] == 4 for img in self.images)

    def split_indices(self, split: str) -> np.ndarray:
        if split not in self.splits:
            raise DatasetError(f"{self.root}: no '{split}' split (have: {', '.join(sorted(self.splits)) or 'none'})")
        return self.splits[split]

    def train_indices(self) -> np.ndarray:
        return self.splits.get("train", np.arange(len(self)))

    def image_float(self, index: int) -> np.ndarray:
        """Image `index` as float32 RGB in [0, 1], transparent pixels composited by the scene's
        background rule (what every method is scored against)."""
        return composite_image(self.images[index], self.background)

    def mask(self, index: int) -> np.ndarray | None:
        """View `index`'s (H, W) bool mask (True = pixel used), None when every pixel is used."""
        return None if self.masks is None else self.masks[index]

    def center(self) -> np.ndarray:
        """The point the training cameras look at: the aabb centre of an object scene, else the
        point closest to every optical axis, or (axes nearly parallel) the point at the LLFF
        focus depth in front of the mean camera."""
        if self.kind == "object":
            return (self.aabb[0].astype(np.float64) + self.aabb[1].astype(np.float64)) / 2.0
        idx = self.train_indices()
        c2w = self.cameras.c2w[idx].double().numpy()
        point = attention_center(c2w)
        if point is not None:
            return point
        forward = -c2w[:, :3, 2].sum(0)
        forward /= np.linalg.norm(forward)
        return c2w[:, :3, 3].mean(0) + forward * focus_depth(self.near[idx], self.far[idx])

    def rig(self) -> CameraRig:
        """The training cameras with what camera paths and viewers need (scene frame)."""
        idx = self.train_indices()
        return CameraRig(cameras=self.cameras[list(int(i) for i in idx)], near=np.asarray(self.near)[idx],
                         far=np.asarray(self.far)[idx], center=self.center(), forward_facing=self.forward_facing,
                         normalization=self.normalization)

    def memory_bytes(self) -> int:
        return sum(img.nbytes for img in self.images)
