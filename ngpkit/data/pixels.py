"""Random ray batches over the pixels of one split, and whole-image rays for evaluation.

Images in memory (a list) are stacked once into a single uint8 tensor on the target device
(padded to the largest size when sizes differ); a batch gathers only its own pixels and converts
those to float, so a large dataset never exists as float32. Images in the on-disk cache
(`ngpkit.data.image_store.CachedImages`) are not copied at all: each batch reads its pixels from
the cache, so memory does not grow with the capture. Both give the same batches for the same
random draws.

A scene with masks (`ngpkit.data.masks`) is sampled over its kept pixels only: masked draws are
redrawn (up to MASK_REDRAWS rounds, the uniform distribution over the kept pixels); the rare
draw still masked after that takes the place of a kept pixel drawn in the same batch, so no
ray of a batch ever lies on a masked pixel and losses need no weights.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields

import numpy as np
import torch

from ngpkit.cameras import generate_rays
from ngpkit.data.image_store import CachedImages
from ngpkit.data.scene import Scene
from ngpkit.errors import DatasetError

MASK_REDRAWS = 16  # rounds of redrawing masked pixels before the leftovers copy kept ones

@dataclass
class RayBatch:
    """Rays with their ground-truth colours. All tensors share one leading shape: (n,) for a random
    batch, (H, W) for a whole view."""

    origins: torch.Tensor  # (..., 3) float32
    directions: torch.Tensor  # (..., 3) float32, unit length unless built with normalize=False
    rgba: torch.Tensor  # (..., 4) float32 in [0, 1], straight (not premultiplied); alpha 1 without alpha
    view: torch.Tensor  # (...,) int64 index into the scene's views
    px: torch.Tensor  # (...,) float32 pixel-centre x (column + 0.5)
    py: torch.Tensor  # (...,) float32 pixel-centre y (row + 0.5)
    near: torch.Tensor  # (...,) float32 the view's near bound
    far: torch.Tensor  # (...,) float32 the view's far bound

    def __len__(self) -> int:
        return int(self.view.numel())

    @property
    def shape(self) -> torch.Size:
        return self.view.shape

    def _map(self, fn) -> RayBatch:
        return RayBatch(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, device: torch.device | str) -> RayBatch:
        return self._map(lambda t: t.to(device))

    def flatten(self) -> RayBatch:
        """The same rays with a single leading dimension."""
        lead = self.view.ndim
        return self._map(lambda t: t.reshape(-1, *t.shape[lead:]))

    def chunks(self, size: int) -> Iterator[RayBatch]:
        """Consecutive pieces of at most `size` rays of the flattened batch (for chunked eval)."""
        flat = self.flatten()
        for start in range(0, len(flat), size):
            yield flat._map(lambda t, a=start: t[a : a + size])


class PixelSampler:
    """Uniform random pixels over every pixel of a split's views, as rays with colours."""

    def __init__(self, scene: Scene, split: str = "train", device: torch.device | str = "cpu", normalize: bool = True):
        self.scene = scene
        self.split = split
        self.device = torch.device(device)
        self.normalize = normalize
        self.indices = np.asarray(scene.split_indices(split), dtype=np.int64)
        if self.indices.size == 0:
            raise DatasetError(f"{scene.root}: split '{split}' has no views")
        images = [scene.images[int(i)] for i in self.indices]
        for i, img in zip(self.indices, images):
            name = scene.names[int(i)]
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] not in (3, 4):
                raise DatasetError(
                    f"{scene.root}: view '{name}': image must be uint8 (H, W, 3|4), got {img.dtype} {img.shape}"
                )
            cam_w, cam_h = int(scene.cameras.width[i]), int(scene.cameras.height[i])
            if (img.shape[1], img.shape[0]) != (cam_w, cam_h):
                raise DatasetError(
                    f"{scene.root}: view '{name}': image is {img.shape[1]}x{img.shape[0]} "
                    f"but its camera says {cam_w}x{cam_h}"
                )
        self.has_alpha = any(img.shape[-1] == 4 for img in images)
        heights = np.array([img.shape[0] for img in images], dtype=np.int64)
        widths = np.array([img.shape[1] for img in images], dtype=np.int64)
        # The on-disk cache is read per batch; images in memory are stacked on the device.
        self.store = scene.images if isinstance(scene.images, CachedImages) else None
        self.images = None if self.store is not None else self._stack(images, heights, widths)
        self.heights = torch.from_numpy(heights).to(self.device)
        self.widths = torch.from_numpy(widths).to(self.device)
        counts = torch.from_numpy(heights * widths)
        self.total_pixels = int(counts.sum())
        self._cum = torch.cumsum(counts, 0).to(self.device)  # pixels up to and including view k
        self._view_ids = torch.from_numpy(self.indices).to(self.device)
        self.cameras = scene.cameras.to(self.device)
        self._near = torch.as_tensor(np.asarray(scene.near, dtype=np.float32)).to(self.device)
        self._far = torch.as_tensor(np.asarray(scene.far, dtype=np.float32)).to(self.device)
        self.masks = scene.masks
        if self.masks is not None:
            for i in self.indices:
                if self.masks.present[i] and tuple(self.masks.shapes[i]) != tuple(scene.images[int(i)].shape[:2]):
                    raise DatasetError(f"{scene.root}: view '{scene.names[int(i)]}': mask is {self.masks.shapes[i][1]}x"
                                       f"{self.masks.shapes[i][0]} but the image is {scene.images[int(i)].shape[1]}x"
                                       f"{scene.images[int(i)].shape[0]}")
            kept = np.where(self.masks.present[self.indices], self.masks.kept[self.indices], heights * widths)
            if kept.sum() == 0:
                raise DatasetError(f"{scene.root}: the masks of split '{split}' leave no pixel to train on")
            self.kept_fraction = float(kept.sum() / (heights * widths).sum())

    def _stack(self, images: list[np.ndarray], heights: np.ndarray, widths: np.ndarray) -> torch.Tensor:
        """(V, H_max, W_max, C) uint8 on the device: the images, zero-padded where smaller, with
        alpha 255 added to RGB views of a scene that has RGBA ones."""
        channels = 4 if self.has_alpha else 3
        h_max, w_max = int(heights.max()), int(widths.max())
        if (heights == h_max).all() and (widths == w_max).all() and all(img.shape[-1] == channels for img in images):
            stacked = torch.from_numpy(np.stack(images))
        else:
            stacked = torch.zeros((len(images), h_max, w_max, channels), dtype=torch.uint8)
            for k, img in enumerate(images):
                h, w = img.shape[:2]
                stacked[k, :h, :w, : img.shape[-1]] = torch.from_numpy(np.asarray(img))
                if img.shape[-1] == 3 and channels == 4:
                    stacked[k, :h, :w, 3] = 255
        return stacked.to(self.device)

    def __len__(self) -> int:
        """Number of views in the split."""
        return int(self.indices.size)

    def _pixels(self, local: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        """float32 RGBA in [0, 1] of pixels (row, col) of the split's views `local` (alpha 1 for RGB)."""
        if self.store is not None:
            if local.ndim == 2:  # a whole view: one sequential read of its image
                img = np.asarray(self.store[int(self.indices[int(local[0, 0])])])
                rgba = np.full(img.shape[:2] + (4,), 255, dtype=np.uint8)
                rgba[..., : img.shape[2]] = img
                pix = torch.from_numpy(rgba)
            else:
                pix = torch.from_numpy(self.store.gather(self.indices[local.cpu().numpy()], row.cpu().numpy(),
                                                         col.cpu().numpy()))
            return pix.to(self.device).float() / 255.0
        pix = self.images[local, row, col].float() / 255.0
        if self.images.shape[-1] == 3:
            pix = torch.cat([pix, torch.ones_like(pix[..., :1])], dim=-1)
        return pix

    def _batch(self, local: torch.Tensor, row: torch.Tensor, col: torch.Tensor,
               offset: torch.Tensor | None = None) -> RayBatch:
        """Rays and colours of pixels (row, col) of the split's views `local` (0..V-1), through the
        pixel centres or through `offset` (n, 2) in [0, 1)^2 inside each pixel."""
        pix = self._pixels(local, row, col)
        view = self._view_ids[local]
        px = col.float() + (0.5 if offset is None else offset[:, 0])
        py = row.float() + (0.5 if offset is None else offset[:, 1])
        origins, dirs = generate_rays(self.cameras, view, px, py, normalize=self.normalize)
        return RayBatch(origins, dirs, pix, view, px, py, self._near[view], self._far[view])

    def sample(self, n: int, generator: torch.Generator, jitter: bool = False) -> RayBatch:
        """`n` pixels drawn uniformly (with replacement) from all pixels of the split; views of
        different sizes are weighted by their pixel counts. With `jitter`, each ray passes through
        a uniformly random point of its pixel instead of the centre."""
        local, row, col = self._draw(n, generator)
        return self.batch_at(local, row, col, generator, jitter)

    def batch_at(self, local: torch.Tensor, row: torch.Tensor, col: torch.Tensor, generator: torch.Generator,
                 jitter: bool = False) -> RayBatch:
        """The training batch of drawn pixels (row, col) of the split's views `local` (on the
        sampler's device): masked pixels redrawn, and with `jitter` each ray through a uniformly
        random point of its pixel (the draws `sample` makes after its own)."""
        if self.masks is not None:
            local, row, col = self._unmasked(local, row, col, generator)
        offset = None
        if jitter:
            offset = torch.rand(len(local), 2, generator=generator, device=generator.device).to(self.device)
        return self._batch(local, row, col, offset)

    def _draw(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        flat = torch.randint(0, self.total_pixels, (n,), generator=generator, device=generator.device)
        flat = flat.to(self.device)
        local = torch.searchsorted(self._cum, flat, right=True)
        offset = flat - (self._cum[local] - self.heights[local] * self.widths[local])
        width = self.widths[local]
        return local, offset // width, offset % width

    def kept(self, local: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        """Whether pixels (row, col) of the split's views `local` are unmasked (bool)."""
        if self.masks is None:
            return torch.ones(local.shape, dtype=torch.bool, device=self.device)
        keep = self.masks.gather(self.indices[local.cpu().numpy()], row.cpu().numpy(), col.cpu().numpy())
        return torch.from_numpy(keep).to(self.device)

    def _unmasked(self, local, row, col, generator):
        """Redraw masked pixels (see the module docstring)."""
        masked = ~self.kept(local, row, col)
        for _ in range(MASK_REDRAWS):
            if not masked.any():
                return local, row, col
            where = torch.nonzero(masked).squeeze(1)
            local[where], row[where], col[where] = self._draw(len(where), generator)
            masked[where] = ~self.kept(local[where], row[where], col[where])
        good = torch.nonzero(~masked).squeeze(1)
        if len(good) == 0:
            raise DatasetError(f"{self.scene.root}: the masks keep too few pixels to sample a batch "
                               f"({self.kept_fraction:.2e} of the split)")
        where = torch.nonzero(masked).squeeze(1)
        pick = good[torch.randint(0, len(good), (len(where),), generator=generator, device=generator.device)
                    .to(self.device)]
        local[where], row[where], col[where] = local[pick], row[pick], col[pick]
        return local, row, col

    def view_rays(self, index: int) -> RayBatch:
        """Every pixel of the split's `index`-th view (0..len-1) as a (H, W) RayBatch."""
        if not 0 <= index < len(self):
            raise IndexError(f"split '{self.split}' has {len(self)} views, asked for {index}")
        h, w = int(self.heights[index]), int(self.widths[index])
        row, col = torch.meshgrid(
            torch.arange(h, device=self.device), torch.arange(w, device=self.device), indexing="ij"
        )
        local = torch.full_like(row, index)
        return self._batch(local, row, col)
