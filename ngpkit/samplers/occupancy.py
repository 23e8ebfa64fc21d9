"""Instant-NGP's cascaded occupancy grid: which cells can hold density, so that marching skips empty space.

State (module buffers, saved with the model): an EMA density per cell `density` [K res^3], `seen`
[K res^3] (False for cells that no training camera sees: never occupied, never evaluated, see
`mark_unseen`), the occupancy `occupancy` [K res^3] and its bitfield (see ngpkit.ops.raymarch for the
layout). Cascade k covers centre ± half * 2^k.

Update rule (every `update_interval` steps, Instant-NGP):
- cells: during the first `warmup_steps` steps every cell once; afterwards `samples_fraction` * K res^3
  uniformly random cells plus as many random currently occupied cells (Instant-NGP: 1/4 each; on a CPU,
  where each update costs about as much as a few training steps, a smaller fraction is a fair trade);
- each chosen cell is evaluated at one uniformly jittered point inside it; several hits keep the maximum;
- every cell decays, sampled ones take the fresh value if larger: density = max(0.95 density, fresh);
- occupied iff density * min_step > min(threshold, mean over cascade 0 of density * min_step)
  (`mean_clamp=True`, Instant-NGP's rule: early in training, when all densities are small, the cells
  above the mean stay occupied); with `mean_clamp=False` simply density * min_step > threshold
  (evaluated as density > threshold / min_step);
- the inner half of cascade k >= 1 is covered by cascade k - 1: it is never evaluated, its occupancy is
  the 2x2x2 OR-pool of the finer cascade (so a coarse lookup never misses finer occupied cells).
Before the first update every cell is occupied.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from ngpkit.errors import NgpError
from ngpkit.ops.raymarch import GridMarch, GridMeta, Marched, block_radius, march_rays

DensityFn = Callable[[torch.Tensor], torch.Tensor]


def pack_bits(occupancy: torch.Tensor) -> torch.Tensor:
    """Bool [N] (N divisible by 8) -> uint8 [N / 8]; cell i is bit (i & 7) of byte i >> 3."""
    weights = torch.tensor([1 << b for b in range(8)], dtype=torch.uint8, device=occupancy.device)
    return (occupancy.reshape(-1, 8).to(torch.uint8) * weights).sum(dim=1).to(torch.uint8)


class OccupancyGrid(nn.Module):
    """A cascaded occupancy grid over `aabb` (cascade 0), with Instant-NGP's update rule; see the module docstring."""

    def __init__(
        self,
        aabb: torch.Tensor,
        n_cascades: int = 1,
        resolution: int = 128,
        *,
        decay: float = 0.95,
        threshold: float = 0.01,
        mean_clamp: bool = True,
        update_interval: int = 16,
        warmup_steps: int = 256,
        samples_fraction: float = 0.25,
        min_step: float | None = None,
        max_step: float | None = None,
        chunk: int = 1 << 18,
    ) -> None:
        super().__init__()
        self.meta = GridMeta.from_aabb(aabb, n_cascades, resolution)
        if not 0.0 < decay <= 1.0 or threshold < 0 or update_interval < 1 or not 0.0 < samples_fraction <= 1.0:
            raise NgpError(
                "occupancy grid: need 0 < decay <= 1, threshold >= 0, update_interval >= 1, 0 < samples_fraction <= 1; "
                f"got {decay}, {threshold}, {update_interval}, {samples_fraction}"
            )
        self.decay, self.threshold, self.mean_clamp = float(decay), float(threshold), bool(mean_clamp)
        self.update_interval, self.warmup_steps = int(update_interval), int(warmup_steps)
        self.samples_fraction, self.chunk = float(samples_fraction), int(chunk)
        default_min, default_max = self.meta.default_steps()
        self.min_step = default_min if min_step is None else float(min_step)
        self.max_step = default_max if max_step is None else float(max_step)
        n = self.meta.n_cells
        self.register_buffer("density", torch.zeros(n))
        self.register_buffer("seen", torch.ones(n, dtype=torch.bool))
        self.register_buffer("occupancy", torch.ones(n, dtype=torch.bool))
        self.register_buffer("bitfield", pack_bits(self.occupancy))
        self.register_buffer("own", self._own_cells(), persistent=False)
        self._derived_cache: dict[str, tuple] = {}  # see _derived

    # --- geometry -------------------------------------------------------------------------------------------
    def _own_cells(self) -> torch.Tensor:
        """Cells not covered by a finer cascade (all of cascade 0, the outer shell of the others)."""
        res, k = self.meta.resolution, self.meta.n_cascades
        own = torch.ones(k, res, res, res, dtype=torch.bool)
        lo, hi = res // 4, 3 * res // 4
        own[1:, lo:hi, lo:hi, lo:hi] = False
        return own.reshape(-1)

    def cell_points(self, cells: torch.Tensor, jitter: torch.Tensor | None = None) -> torch.Tensor:
        """World positions of `cells` (linear indices), at the cell centre or at `jitter` in [0,1)^3 inside it."""
        res = self.meta.resolution
        per = res**3
        k, rem = cells // per, cells % per
        ijk = torch.stack([rem // (res * res), (rem // res) % res, rem % res], dim=1).to(torch.float32)
        offset = torch.full_like(ijk, 0.5) if jitter is None else jitter
        unit = (ijk + offset) / res * 2.0 - 1.0  # [-1, 1) within the cascade
        center = torch.tensor(self.meta.center, dtype=torch.float32, device=cells.device)
        half = torch.tensor(self.meta.half, dtype=torch.float32, device=cells.device)
        return center + unit * half * (2.0 ** k.to(torch.float32))[:, None]

    # --- update ---------------------------------------------------------------------------------------------
    def _usable(self) -> torch.Tensor:
        """Cells that may be occupied: own (not duplicated by a finer cascade) and seen."""
        return self.own & self.seen if self.meta.n_cascades > 1 else self.seen

    def _choose_cells(self, step: int) -> torch.Tensor:
        usable = self._usable()
        if step < self.warmup_steps:
            return usable.nonzero().squeeze(1)
        n = self.meta.n_cells
        m = max(1, int(self.samples_fraction * n))
        uniform = torch.randint(0, n, (m,), device=usable.device)
        uniform = uniform[usable[uniform]]
        occupied = (self.occupancy & usable).nonzero().squeeze(1)
        if occupied.numel() == 0:
            return uniform
        return torch.cat([uniform, occupied[torch.randint(0, occupied.numel(), (m,), device=usable.device)]])

    @torch.no_grad()
    def update(self, step: int, density_fn: DensityFn, *, force: bool = False) -> bool:
        """Refresh the grid from `density_fn` (world points [M,3] -> densities [M]) if `step` is an update step.

        Returns True when an update ran. The density function is called in chunks of `chunk` points.
        """
        if not force and step % self.update_interval != 0:
            return False
        cells = self._choose_cells(step)
        points = self.cell_points(cells, torch.rand(cells.numel(), 3, device=cells.device))
        parts = [density_fn(points[i : i + self.chunk]).reshape(-1) for i in range(0, len(points), self.chunk)]
        fresh = (torch.cat(parts) if len(parts) > 1 else parts[0] if parts else torch.zeros(0)).to(torch.float32)
        if fresh.shape != (cells.numel(),):
            raise NgpError(f"occupancy update: density_fn returned {fresh.numel()} values for {cells.numel()} points")
        self.density.mul_(self.decay)  # every cell decays ...
        self.density.scatter_reduce_(0, cells, fresh.clamp(min=0), "amax")  # ... sampled ones keep the max
        self._refresh_occupancy()
        return True

    def _refresh_occupancy(self) -> None:
        occ = self._occupancy_at(self.threshold)
        self.occupancy.copy_(occ)
        self.bitfield.copy_(pack_bits(occ))

    def _occupancy_at(self, threshold: float) -> torch.Tensor:
        """bool [K res^3]: the occupancy rule of the module docstring at `threshold`."""
        thr = threshold
        if self.mean_clamp:
            per = self.meta.resolution**3
            thr = min(thr, float(self.density[:per].mean()) * self.min_step)
        occ = torch.gt(self.density, thr / self.min_step)
        occ &= self._usable()
        res = self.meta.resolution
        grid = occ.view(self.meta.n_cascades, res, res, res)
        lo, hi, h = res // 4, 3 * res // 4, res // 2
        for k in range(1, self.meta.n_cascades):
            pooled = grid[k - 1].view(h, 2, h, 2, h, 2).any(dim=5).any(dim=3).any(dim=1)
            grid[k, lo:hi, lo:hi, lo:hi] = pooled
        return occ

    @torch.no_grad()
    def _stricter(self, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(bitfield, block radii) of the occupancy at another threshold, kept until the occupancy
        is refreshed."""
        def compute():
            bits = pack_bits(self._occupancy_at(threshold))
            return bits, block_radius(bits, self.meta)

        return self._derived(f"at {threshold!r}", self.occupancy, compute)  # refreshed with the occupancy

    @torch.no_grad()
    def mark_unseen(self, c2w: torch.Tensor, fx, fy, cx, cy, width, height, *, chunk: int = 4096) -> int:
        """Mark cells that no camera sees as never occupied (Instant-NGP does this for NeRF training).

        Cameras: c2w (N,4,4) OpenGL camera-to-world, pinhole intrinsics per view (tensors (N,) or scalars).
        Visibility is decided per block of 4^3 cells: a block counts as seen when its bounding sphere
        (enlarged by half, a margin for lens distortion) projects at least partly inside an image, in front
        of the camera. Returns the number of cells marked.
        """
        n = c2w.shape[0]
        fx, fy, cx, cy, width, height = (
            torch.as_tensor(v, dtype=torch.float32).expand(n) for v in (fx, fy, cx, cy, width, height)
        )
        rot = c2w[:, :3, :3].to(torch.float32)  # world -> camera: (p - pos) @ rot
        offset = (c2w[:, :3, 3].to(torch.float32)[:, None, :] @ rot).squeeze(1)  # pos @ rot, (N, 3)
        g = 4
        res, n_casc = self.meta.resolution, self.meta.n_cascades
        nb = res // g
        k, i, j, l = torch.meshgrid(*(torch.arange(m) for m in (n_casc, nb, nb, nb)), indexing="ij")
        ijk = torch.stack([i, j, l], dim=-1).reshape(-1, 3).to(torch.float32)
        scale = (2.0 ** k.reshape(-1).to(torch.float32))[:, None]
        center = torch.tensor(self.meta.center, dtype=torch.float32)
        half = torch.tensor(self.meta.half, dtype=torch.float32)
        points = center + ((ijk + 0.5) * g / res * 2.0 - 1.0) * half * scale
        radius = 1.5 * float(half.norm()) * g / res * scale[:, 0]
        seen = torch.zeros(points.shape[0], dtype=torch.bool)
        for a in range(0, points.shape[0], chunk):
            p, r = points[a : a + chunk], radius[a : a + chunk, None]
            cam = torch.einsum("bj,njk->bnk", p, rot) - offset[None]
            depth = -cam[..., 2]
            d = depth.clamp(min=1e-6)
            u = fx * cam[..., 0] / d + cx
            v = -fy * cam[..., 1] / d + cy
            mu, mv = fx * r / d, fy * r / d
            inside = (u > -mu) & (u < width + mu) & (v > -mv) & (v < height + mv) & (depth > 0)
            seen[a : a + chunk] = (inside | (depth.abs() < r)).any(dim=1)
        seen = seen.view(n_casc, nb, 1, nb, 1, nb, 1).expand(n_casc, nb, g, nb, g, nb, g).reshape(-1)
        self.seen.copy_(seen)
        self._refresh_occupancy()
        return int((~seen & self.own).sum())

    # --- queries --------------------------------------------------------------------------------------------
    def _derived(self, name: str, source: torch.Tensor, compute: Callable[[], object]):
        """`compute()`, kept under `name` until `source` changes (an update writes it in place, a
        load copies into it: either bumps its version; a move to another device gives new storage)."""
        key = (source.data_ptr(), source._version)
        cached = self._derived_cache.get(name)
        if cached is None or cached[0] != key:
            cached = (key, compute())
            self._derived_cache[name] = cached
        return cached[1]

    @torch.no_grad()
    def block_radius(self) -> torch.Tensor:
        """ngpkit.ops.raymarch.block_radius of the bitfield, kept until the bitfield changes."""
        return self._derived("block_radius", self.bitfield, lambda: block_radius(self.bitfield, self.meta))

    @torch.no_grad()
    def occupied_box(self) -> torch.Tensor | None:
        """[[min x,y,z],[max x,y,z]] enclosing every occupied cell (float32, the grid's frame), or None
        when no cell is occupied. Rays clipped to it march exactly the same occupied cells; those
        that miss it march nothing. Kept until the occupancy changes."""
        return self._derived("occupied_box", self.occupancy, self._occupied_box)

    def _occupied_box(self) -> torch.Tensor | None:
        res, k = self.meta.resolution, self.meta.n_cascades
        grid = self.occupancy.view(k, res, res, res)
        center = torch.tensor(self.meta.center, dtype=torch.float64)
        half = torch.tensor(self.meta.half, dtype=torch.float64)
        lo, hi = None, None
        for c in range(k):
            cells = grid[c].nonzero()
            if cells.numel() == 0:
                continue
            scale = half * 2.0**c
            c_lo = center + (cells.amin(dim=0).double() / res * 2.0 - 1.0) * scale
            c_hi = center + ((cells.amax(dim=0).double() + 1.0) / res * 2.0 - 1.0) * scale
            lo = c_lo if lo is None else torch.minimum(lo, c_lo)
            hi = c_hi if hi is None else torch.maximum(hi, c_hi)
        return None if lo is None else torch.stack([lo, hi]).float()

    def occupancy_fraction(self) -> float:
        """Fraction of own (non-duplicated) cells that are occupied."""
        return float(self.occupancy[self.own].float().mean())

    def cascade_occupancy(self) -> list[float]:
        """Fraction of occupied cells per cascade (each over its whole cube, finest first)."""
        return [float(v) for v in self.occupancy.reshape(self.meta.n_cascades, -1).float().mean(dim=1)]

    def march(
        self,
        origins: torch.Tensor,
        dirs: torch.Tensor,
        t_near: torch.Tensor | float,
        t_far: torch.Tensor | float,
        *,
        cone_angle: float = 0.0,
        max_samples_per_ray: int = 1024,
        jitter: torch.Tensor | None = None,
        threshold: float | None = None,
    ) -> Marched:
        """March rays through this grid with its step sizes (ngpkit.ops.raymarch.march_rays); with
        `threshold`, through the cells that the occupancy rule keeps at that threshold instead (a
        stricter one skips cells of faint density: rendering)."""
        march = self.march_tables(threshold, cone_angle)
        return march_rays(
            origins, dirs, t_near, t_far, march.bits, self.meta, blocks=march.blocks,
            min_step=self.min_step, max_step=self.max_step, cone_angle=cone_angle,
            max_samples_per_ray=max_samples_per_ray, jitter=jitter,
        )  # fmt: skip

    def march_tables(self, threshold: float | None = None, cone_angle: float = 0.0) -> GridMarch:
        """What `march` marches with (the cells at `threshold`, default the grid's own), for a
        renderer that marches natively itself (`ngpkit.ops.grid_render`)."""
        stricter = threshold is not None and threshold != self.threshold
        bits, blocks = self._stricter(float(threshold)) if stricter else (self.bitfield, self.block_radius())
        return GridMarch(bits.reshape(-1).contiguous(), blocks, self.meta, self.min_step, self.max_step, cone_angle)
