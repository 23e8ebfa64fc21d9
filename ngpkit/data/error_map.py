"""Error-map ray sampling (instant-ngp's "sample image ~error" and "sample focal plane ~error").

Each training view has a coarse map of cells (res x res, the same for every view). Training
deposits each ray's loss into its view's map (bilinearly at the pixel's position), divided by
the probability with which its pixel was drawn relative to uniform sampling, so that a window's
map estimates the views' own error whatever drew the pixels. After a window of steps the map
becomes the sampling distribution of the next window: a cell of view v is drawn with

    p(v, c) = (1 - u) * E(v, c) / sum E + u * n(v, c) / N,

E the window's deposited error, n(v, c) the cell's pixels, N all pixels, u = `UNIFORM_SHARE`
(a floor that keeps every pixel in play and bounds the deposit's ratio by 1 / u); the pixel is
then uniform within the cell. The loss itself is not divided by that probability: as in
instant-ngp, the point is to spend the steps where the images are not fitted yet, which changes
the weighting of the objective, not only its variance. The map is emptied after each window;
windows start at 128 steps and grow by 1.5x, and the cell count of a window follows
instant-ngp's rule res = 3.5 * (rays per view in the window)^(1/4), at most the smallest view's
side. Before the first window ends the pixels are uniform (`PixelSampler.sample`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ngpkit.data.pixels import PixelSampler, RayBatch

UNIFORM_SHARE = 0.1  # share of the draws that stay uniform over all pixels
FIRST_WINDOW = 128  # steps of the first window (instant-ngp's n_steps_between_error_map_updates)
WINDOW_GROWTH = 1.5  # each window is this much longer than the one before


def window_resolution(steps: int, rays: int, views: int, max_side: int) -> int:
    """Cells per side of a window's maps: 3.5 * (rays per view in the window)^(1/4)
    (instant-ngp's rule), between 1 and `max_side`."""
    per_view = steps * rays / max(views, 1)
    return int(min(max(int(per_view ** 0.25 * 3.5), 1), max_side))


class ErrorMapSampler:
    """Training pixels drawn in proportion to the views' running error (see the module
    docstring), over a `PixelSampler`'s views, rays and colours.

    `sample` draws a batch; `record` deposits the batch's per-ray loss after the step and, at the
    end of a window, turns the map into the next window's distribution. `reduce` sums a map over
    data-parallel workers (each deposits its share of the batch)."""

    def __init__(self, pixels: PixelSampler, reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 first_window: int = FIRST_WINDOW):
        self.pixels = pixels
        self.reduce = reduce
        self.views = len(pixels)
        self.heights, self.widths = pixels.heights.cpu(), pixels.widths.cpu()  # (V,) pixels of each view
        self.max_side = int(min(int(self.heights.min()), int(self.widths.min())))
        self._local = torch.full((int(pixels._view_ids.max()) + 1,), -1, dtype=torch.int64)
        self._local[pixels._view_ids.cpu()] = torch.arange(self.views)
        self.window, self.since = first_window, 0
        self.errors: torch.Tensor | None = None  # (V, res, res) float64: this window's deposits
        self.pmf: torch.Tensor | None = None  # (V, res, res) float64: p(v, c), drawn from; None: uniform
        self.cdf: torch.Tensor | None = None  # (V * res * res,) float64, cumulative p(v, c); None: uniform
        self.density: torch.Tensor | None = None  # (V, res, res): p(v, c) / n(v, c) * N, a pixel's pdf over uniform's

    # --- the cells -------------------------------------------------------------------------
    def _edges(self, res: int, cell: torch.Tensor, views: torch.Tensor, sizes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """First and one-past-last pixel (rows or columns) of cells `cell` (0..res-1) of `views`."""
        size = sizes[views]
        return cell * size // res, (cell + 1) * size // res

    def _cell_pixels(self, res: int) -> torch.Tensor:
        """(V, res, res) pixel counts of every cell."""
        k = torch.arange(res + 1)
        rows = torch.diff(k[None, :] * self.heights[:, None] // res, dim=1)  # (V, res)
        cols = torch.diff(k[None, :] * self.widths[:, None] // res, dim=1)
        return (rows[:, :, None] * cols[:, None, :]).double()

    @property
    def resolution(self) -> int | None:
        """Cells per side of the distribution now drawn from (None: uniform)."""
        return None if self.density is None else int(self.density.shape[-1])

    # --- drawing ---------------------------------------------------------------------------
    def sample(self, n: int, generator: torch.Generator, jitter: bool = False) -> RayBatch:
        """`n` training rays: uniform pixels before the first window ends, then by the map."""
        if self.cdf is None:
            return self.pixels.sample(n, generator, jitter=jitter)
        res = self.resolution
        u = torch.rand(n, 3, generator=generator, dtype=torch.float64, device=generator.device).cpu()
        flat = torch.searchsorted(self.cdf, u[:, 0] * self.cdf[-1], right=True).clamp_(max=self.cdf.numel() - 1)
        local, cell = flat // (res * res), flat % (res * res)
        r0, r1 = self._edges(res, cell // res, local, self.heights)
        c0, c1 = self._edges(res, cell % res, local, self.widths)
        row = torch.minimum(r0 + (u[:, 1] * (r1 - r0)).long(), r1 - 1)
        col = torch.minimum(c0 + (u[:, 2] * (c1 - c0)).long(), c1 - 1)
        device = self.pixels.device
        return self.pixels.batch_at(local.to(device), row.to(device), col.to(device), generator, jitter)

    # --- learning the map ------------------------------------------------------------------
    def record(self, batch: RayBatch, loss: torch.Tensor, rays: int | None = None) -> None:
        """Deposit the per-ray `loss` (R,) of `batch` (as `sample` drew it, or a worker's share
        of it, `rays` then the whole batch's count) and end the window when its steps are done."""
        local = self._local[batch.view.cpu().long()]
        px, py = batch.px.cpu().double(), batch.py.cpu().double()
        heights, widths = self.heights[local].double(), self.widths[local].double()
        if self.errors is None:  # the window's first step: its cell count follows its rays
            res = window_resolution(self.window, rays or len(batch), self.views, self.max_side)
            self.errors = torch.zeros(self.views, res, res, dtype=torch.float64)
        res = int(self.errors.shape[-1])
        deposit = loss.detach().cpu().double() / self._density_at(local, px, py)
        x = (px / widths * res - 0.5).clamp(0.0, res - 1.0)
        y = (py / heights * res - 0.5).clamp(0.0, res - 1.0)
        x0, y0 = x.floor().long().clamp(max=max(res - 2, 0)), y.floor().long().clamp(max=max(res - 2, 0))
        fx, fy = x - x0, y - y0
        x1, y1 = (x0 + 1).clamp(max=res - 1), (y0 + 1).clamp(max=res - 1)
        flat = self.errors.view(-1)
        for yy, xx, w in ((y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)), (y1, x0, (1 - fx) * fy),
                          (y1, x1, fx * fy)):
            flat.index_add_(0, (local * res + yy) * res + xx, w * deposit)
        self.since += 1
        if self.since >= self.window:
            self._end_window()

    def _density_at(self, local: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
        """The pdf of pixels (px, py) of views `local` relative to uniform (1 before the first window)."""
        if self.density is None:
            return torch.ones_like(px)
        res = self.resolution
        return self.density[local, self._cell_of(res, py, self.heights[local]),
                            self._cell_of(res, px, self.widths[local])]

    @staticmethod
    def _cell_of(res: int, position: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        """The cell (0..res-1) whose pixels [c * size // res, (c + 1) * size // res) hold pixel
        floor(position): the largest c with c * size // res <= pixel."""
        pixel = position.floor().long().clamp(min=0)
        return (((pixel + 1) * res - 1) // size).clamp(0, res - 1)

    def _end_window(self) -> None:
        errors = self.errors if self.reduce is None else self.reduce(self.errors)
        res = int(errors.shape[-1])
        pixels = self._cell_pixels(res)
        uniform = pixels / pixels.sum()
        total = float(errors.clamp_min(0).sum())
        share = errors.clamp_min(0) / total if total > 0 else uniform
        self._draw_from((1 - UNIFORM_SHARE) * share + UNIFORM_SHARE * uniform)
        self.errors, self.since = None, 0
        self.window = int(self.window * WINDOW_GROWTH)

    def _draw_from(self, pmf: torch.Tensor) -> None:
        """Draw from now on by `pmf` (V, res, res), the probability of each cell (float64): its
        cumulative sum and each pixel's pdf relative to uniform follow from it."""
        pixels = self._cell_pixels(int(pmf.shape[-1]))
        self.pmf = pmf
        self.cdf = torch.cumsum(pmf.reshape(-1), 0)
        self.density = pmf / pixels.clamp_min(1) * pixels.sum()

    # --- checkpoints -----------------------------------------------------------------------
    def state(self) -> dict:
        """Everything `load` needs for a resumed run to draw what an uninterrupted one would."""
        return {"window": self.window, "since": self.since, "errors": self.errors, "pmf": self.pmf}

    def load(self, state: dict) -> None:
        self.window, self.since = int(state["window"]), int(state["since"])
        self.errors, self.pmf, self.cdf, self.density = state["errors"], None, None, None
        if state.get("pmf") is not None:
            self._draw_from(state["pmf"])
        elif state.get("cdf") is not None:  # checkpoints from before the pmf was stored instead
            self.cdf, self.density = state["cdf"], state["density"]
