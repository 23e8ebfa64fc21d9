"""What NeRF and Instant-NGP share: the scene in the method's frame, chunked whole-camera renders
with depth in the dataset's units, and the query protocol export and the viewer use
(`ngpkit.tasks.protocol.RadianceQuery`). Scoring is not here: see `ngpkit.evaluation`."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch

from ngpkit.cameras import Cameras, generate_rays, image_pixels
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.errors import NgpError
from ngpkit.render.workers import map_in_workers
from ngpkit.volume import RenderOutput

# (cameras, index, pixel-centre xs, ys, near, far) -> the chunk's render
PixelRenderer = Callable[[Cameras, int, torch.Tensor, torch.Tensor, float, float], RenderOutput]
Chunk = TypeVar("Chunk")  # what one chunk of rays gives


class RadianceTask:
    """Base for radiance-field tasks: subclasses implement `render_rays` and `query`."""

    chunk: int = 8192  # rays per rendering chunk: bounds memory for any image size
    pixel_sampler: PixelSampler | None  # draws the training pixels and their rays

    def __init__(self, scene: Scene, device: torch.device, normalize_dirs: bool = True):
        self.scene = scene  # in the method's frame
        self.device = device
        self.normalize_dirs = normalize_dirs
        self.normalization = scene.normalization  # dataset frame -> method frame

    def require_pixel_sampler(self) -> PixelSampler:
        if self.pixel_sampler is None:
            raise NgpError(f"{self.scene.root}: this scene was opened without its images; training needs them")
        return self.pixel_sampler

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene's region of interest in the method's frame."""
        return self.scene.aabb[0].astype(np.float64), self.scene.aabb[1].astype(np.float64)

    def query(self, points: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density and colour of the trained field at points (method frame) seen along dirs."""
        raise NotImplementedError(f"{type(self).__name__} must implement query")

    def render_rays(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor,
                    far: torch.Tensor) -> RenderOutput:
        """Render rays of the method's frame; depth is the expected distance along each ray in
        that frame (not divided by the opacity)."""
        raise NotImplementedError(f"{type(self).__name__} must implement render_rays")

    @torch.no_grad()
    def render_camera(self, cameras: Cameras, index: int, near: float, far: float) -> dict[str, np.ndarray]:
        """Render camera `index` of `cameras` (method frame) in chunks of rays, so memory stays
        bounded for any image size: rgb (H, W, 3), depth (H, W: expected distance along each
        pixel's ray in the dataset's units) and opacity (H, W) as numpy."""
        return self.render_camera_with(self.render_pixels, cameras, index, near, far)

    def render_camera_with(self, render_pixels: PixelRenderer, cameras: Cameras, index: int, near: float,
                           far: float) -> dict[str, np.ndarray]:
        """`render_camera` with `render_pixels(cameras, index, px, py, near, far)` rendering each
        chunk (a subclass's, with what it computed for the whole image bound to it: no state on
        the task, which a viewer and validation may render from two threads)."""
        width, height = int(cameras.width[index]), int(cameras.height[index])
        px, py = image_pixels(width, height)

        def chunk(sl: slice) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            out = render_pixels(cameras, index, px[sl], py[sl], near, far)
            return out.rgb.float().cpu(), out.depth.float().cpu(), out.opacity.float().cpu()

        rgb, depth, opacity = zip(*self.map_chunks(chunk, px.numel()))
        return {
            "rgb": torch.cat(rgb).clamp(0, 1).reshape(height, width, 3).numpy(),
            "depth": (torch.cat(depth) / self.normalization.scale).reshape(height, width).numpy(),
            "opacity": torch.cat(opacity).reshape(height, width).numpy(),
        }

    def map_chunks(self, fn: Callable[[slice], Chunk], n_rays: int) -> list[Chunk]:
        """`fn` of each slice of `self.chunk` rays of `n_rays`, in order, the chunks rendered side by
        side by `map_in_workers`."""
        return map_in_workers(fn, [slice(s, s + self.chunk) for s in range(0, n_rays, self.chunk)], self.device)

    def render_pixels(self, cameras: Cameras, index: int, px: torch.Tensor, py: torch.Tensor, near: float,
                      far: float, **render_options) -> RenderOutput:
        """Render the pixels (px, py) (centres, one chunk of `render_camera`) of camera `index`;
        `render_options` go to the subclass's `render_rays`."""
        o, d = generate_rays(cameras, index, px, py, normalize=self.normalize_dirs)
        n = torch.full((o.shape[0],), float(near))
        f = torch.full((o.shape[0],), float(far))
        return self.render_rays(o.to(self.device), d.to(self.device), n.to(self.device), f.to(self.device),
                                **render_options)

    # the floater report of `ngp eval`: weight in the first tenth of each view's depth range
    NEAR_FRACTION = 0.1
    NEAR_STRIDE = 4  # every 4th pixel of each row and column (1/16 of a frame's rays)

    @torch.no_grad()
    def near_weight_share(self, scene: Scene, index: int, opacity: np.ndarray) -> float | None:
        """The share of view `index`'s rendered weight that lies closer than a tenth of its depth
        range, near + 0.1 (far - near) with the view's bounds: fog and floaters in front of the
        camera as a number. The rays of every NEAR_STRIDE-th pixel are rendered again, cut at that
        distance (`render_rays` honouring its far bound: every weight before the cut is the same as
        in the whole ray), and their opacity is divided by the whole render's `opacity` (H, W) at
        the same pixels; 0 for a view that renders empty, None where the renderer cannot cut its
        rays (`cut_options`)."""
        if self.cut_options is None:
            return None
        cameras = scene.cameras
        near, far = float(scene.near[index]), float(scene.far[index])
        cut = near + self.NEAR_FRACTION * (far - near)
        stride = self.NEAR_STRIDE
        ys, xs = torch.arange(0, opacity.shape[0], stride), torch.arange(0, opacity.shape[1], stride)
        px, py = (xs.float() + 0.5).repeat(len(ys)), (ys.float() + 0.5).repeat_interleave(len(xs))

        def chunk(sl: slice) -> torch.Tensor:
            return self.render_pixels(cameras, index, px[sl], py[sl], near, cut, **self.cut_options).opacity.float().cpu()

        cut_opacity = self.map_chunks(chunk, px.numel())
        whole = float(opacity[::stride, ::stride].astype(np.float64).sum())
        return float(torch.cat(cut_opacity).double().sum()) / whole if whole > 0 else 0.0

    @property
    def cut_options(self) -> dict | None:
        """What `render_rays` needs to stop its rays at their `far` argument (nothing: the default
        renderers use it as the end of the ray; None: it cannot)."""
        return {}

    def render_view(self, scene: Scene, index: int) -> dict[str, np.ndarray]:
        """Render view `index` of `scene` (method frame) with its own camera and bounds."""
        return self.render_camera(scene.cameras, index, float(scene.near[index]), float(scene.far[index]))
