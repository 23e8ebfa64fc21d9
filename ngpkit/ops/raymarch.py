"""Occupancy-grid ray marching into packed samples (Instant-NGP style).

The grid: `n_cascades` cascades of `resolution`^3 cells; cascade k covers the box centre ± half * 2^k.
Occupancy is a bitfield, uint8 [K * res^3 / 8]: cell (k, x, y, z) has linear index
k res^3 + (x res + y) res + z, stored in bit (index & 7) of byte index >> 3.

Marching, per ray, in float32 (the native kernel performs exactly these operations, so both backends
emit bit-identical samples):

- the ray is clipped to the outermost cascade and to [t_near, t_far]: t in [ts, te);
  an optional jitter j in [0, 1) moves the start to ts + j dt(ts);
- step length dt(t) = clamp(t cone_angle, min_step, max_step); with cone_angle 0 the steps lie on the
  lattice t_i = ts + i dt (no accumulated rounding);
- step [t0, t1 = min(t0 + dt, te)] is tested at its midpoint in cascade
  mip = max(the finest cascade containing the point, the cascade whose cells are 2-4 dt wide);
  an occupied step is emitted, an empty one makes the ray skip all later steps whose midpoint lies before
  the point where the ray leaves that cell (Instant-NGP's jump to the next cell boundary, kept on the
  step lattice so that samples do not depend on where a skip started) or, when the whole block of
  B^3 cells around it is empty, the largest empty cube of blocks around that block (a two-level
  lookup, `block_radius`: fewer steps through empty space, same samples up to rounding at cell
  faces; B = 2 by default, which on a trained lego grid marches in 0.6 of the time of B = 8);
- at most `max_samples_per_ray` samples are emitted; `Marched.t_resume` tells where each ray stopped,
  so that marching can continue from there (the march in rounds, `ngpkit.render.rounds`).

Directions should be unit length: then dt is a world distance. Components below 1e-9 in magnitude are
replaced by ±1e-9 so that the cell-exit distances stay finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ngpkit.errors import NgpError
from ngpkit.ops.backend import use_native
from ngpkit.ops.packed_samples import PackedSamples

_TINY_DIR = 1e-9
_MAX_CASCADES = 24


@dataclass(frozen=True)
class Marched:
    """What a march returns: the samples, and where it stopped each ray (a march continued from
    there emits the samples this one would have emitted next)."""

    samples: PackedSamples
    t_resume: torch.Tensor  # (R,) float32


@dataclass(frozen=True)
class GridMeta:
    """Geometry of a cascaded occupancy grid: cascade 0 is centre ± half, cascade k is centre ± half * 2^k."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    n_cascades: int
    resolution: int

    @staticmethod
    def from_aabb(aabb: torch.Tensor, n_cascades: int = 1, resolution: int = 128) -> GridMeta:
        aabb = torch.as_tensor(aabb, dtype=torch.float64)
        if aabb.shape != (2, 3) or not bool((aabb[1] > aabb[0]).all()):
            raise NgpError(f"occupancy grid: aabb must be [[min x,y,z],[max x,y,z]] with max > min, got {aabb.tolist()}")
        if not 1 <= n_cascades <= _MAX_CASCADES:
            raise NgpError(f"occupancy grid: n_cascades must be in 1..{_MAX_CASCADES}, got {n_cascades}")
        if resolution < 8 or resolution % 8:
            raise NgpError(f"occupancy grid: resolution must be a multiple of 8, got {resolution}")
        center = ((aabb[0] + aabb[1]) / 2).tolist()
        half = ((aabb[1] - aabb[0]) / 2).tolist()
        return GridMeta(tuple(center), tuple(half), int(n_cascades), int(resolution))

    @property
    def n_cells(self) -> int:
        return self.n_cascades * self.resolution**3

    def default_steps(self) -> tuple[float, float]:
        """(min_step, max_step) as Instant-NGP: sqrt(3)/1024 of the cascade-0 box side, and one cell diagonal
        of the coarsest cascade."""
        side = 2.0 * max(self.half)
        return math.sqrt(3.0) / 1024.0 * side, math.sqrt(3.0) * side * 2 ** (self.n_cascades - 1) / self.resolution


@dataclass(frozen=True)
class GridMarch:
    """What a march through an occupancy grid needs (`ngpkit.ops.raymarch.march_rays`' arguments):
    the bitfield and block radii to march, the grid, the step bounds and the cone angle."""

    bits: torch.Tensor
    blocks: torch.Tensor
    meta: GridMeta
    min_step: float
    max_step: float
    cone_angle: float


def _f32(value: float) -> torch.Tensor:
    return torch.tensor(value, dtype=torch.float32)


def marching_frame(meta: GridMeta) -> tuple[list[float], list[float], float]:
    """(centre, scale, bound): points in cascade-0 grid units are (x - centre) * scale, and the
    outermost cascade spans +-bound there; float32 values (shared by every marcher)."""
    center = [float(v) for v in torch.tensor(meta.center, dtype=torch.float32)]
    scale = [float(v) for v in torch.tensor([meta.resolution / (2.0 * h) for h in meta.half], dtype=torch.float32)]
    return center, scale, float(_f32(meta.resolution / 2 * 2 ** (meta.n_cascades - 1)))


def kernel_scales(meta: GridMeta) -> tuple[float, float]:
    """(inv_hr, dt_scale) as the native marcher takes them: 2 / res, and res / the largest half
    side (a step's length in half cascade-0 cells per unit), rounded to float32."""
    return float(_f32(2.0 / meta.resolution)), float(_f32(meta.resolution / max(meta.half)))


def _prepare(origins, dirs, t_near, t_far, meta: GridMeta, min_step, max_step, cone, jitter):
    """Rays in cascade-0 grid units relative to the centre, clipped to the outermost cascade (shared by both paths)."""
    o = origins.detach().to(torch.float32)
    d = dirs.detach().to(torch.float32)
    tiny = _f32(_TINY_DIR)
    d = torch.where(d.abs() < tiny, torch.where(d < 0, -tiny, tiny), d)
    center_values, scale_values, bound_value = marching_frame(meta)
    center = torch.tensor(center_values, dtype=torch.float32)
    scale = torch.tensor(scale_values, dtype=torch.float32)
    qo = ((o - center) * scale).contiguous()
    qd = (d * scale).contiguous()
    igd = (1.0 / qd).contiguous()
    bound = _f32(bound_value)
    ta = (-bound - qo) * igd
    tb = (bound - qo) * igd
    t_in = torch.minimum(ta, tb).amax(dim=1)
    t_out = torch.maximum(ta, tb).amin(dim=1)
    ts = torch.maximum(t_near.detach().to(torch.float32), t_in)
    te = torch.minimum(t_far.detach().to(torch.float32), t_out).contiguous()
    if jitter is not None:
        dt0 = torch.minimum(torch.maximum(ts * _f32(cone), _f32(min_step)), _f32(max_step))
        ts = ts + jitter.detach().to(torch.float32) * dt0
    return qo, qd, igd, ts.contiguous(), te


BLOCK_SIDES = (1, 2, 4, 8)
DEFAULT_BLOCK_SIDE = 2  # an 800x800 lego frame: march 0.93 s with B = 8, 0.67 with 4, 0.56 with 2 and 1


def block_side(blocks: torch.Tensor, meta: GridMeta) -> int:
    """B of a block-radius array: its blocks are B^3 cells (B in BLOCK_SIDES), read from its size."""
    for side in BLOCK_SIDES:
        if blocks.numel() * side**3 == meta.n_cells:
            return side
    raise NgpError(f"march_rays: blocks must be uint8 with one entry per B^3 cells (B in {BLOCK_SIDES}) of a grid "
                   f"of {meta.n_cells} cells, got {blocks.numel()} entries")


def occupied_cells(bits: torch.Tensor, meta: GridMeta) -> torch.Tensor:
    """bool [K, res, res, res]: the bitfield unpacked (bit j of byte b is cell 8 b + j)."""
    shifts = torch.arange(8, dtype=torch.uint8)
    cells = (bits.reshape(-1, 1) >> shifts) & 1
    res = meta.resolution
    return cells.bool().view(meta.n_cascades, res, res, res)


def block_field(bits: torch.Tensor, meta: GridMeta, side: int = DEFAULT_BLOCK_SIDE) -> torch.Tensor:
    """uint8 [K (res/side)^3]: 1 where a side^3-cell block has an occupied cell."""
    nb = meta.resolution // side
    if side == 8:  # z runs of 8 cells are one byte
        b = bits.view(meta.n_cascades, nb, 8, nb, 8, nb)
        return (b.amax(dim=(2, 4)) > 0).to(torch.uint8).reshape(-1).contiguous()
    cells = occupied_cells(bits, meta).view(meta.n_cascades, nb, side, nb, side, nb, side)
    return cells.any(dim=6).any(dim=4).any(dim=2).to(torch.uint8).reshape(-1).contiguous()


def _dilate(mask: torch.Tensor) -> torch.Tensor:
    """bool [K, n, n, n] grown by one cell in every direction (diagonals included): three
    separable passes of shifted ORs (max_pool3d is ~50x slower here)."""
    n = mask.shape[1]
    for dim in (1, 2, 3):
        grown = mask.clone()
        grown.narrow(dim, 1, n - 1).logical_or_(mask.narrow(dim, 0, n - 1))
        grown.narrow(dim, 0, n - 1).logical_or_(mask.narrow(dim, 1, n - 1))
        mask = grown
    return mask


def block_radius(bits: torch.Tensor, meta: GridMeta, side: int = DEFAULT_BLOCK_SIDE) -> torch.Tensor:
    """uint8 [K (res/side)^3], what the marcher skips by: 0 for a block of side^3 cells with an
    occupied cell, else 1 + r where the cube of blocks within r (Chebyshev distance) of it is
    empty, r as large as the grid allows (capped at 254). For every cascade but the outermost, the
    cube also stays inside the cascade's grid (beyond it a coarser cascade's cells, perhaps
    occupied, take over); past the outermost one there is nothing to march. A ray in a big empty
    region then crosses it in a few steps instead of one step per block; smaller blocks cost more
    to compute (once per grid update) and skip closer to the occupied cells."""
    if side not in BLOCK_SIDES:
        raise NgpError(f"block_radius: side must be one of {BLOCK_SIDES}, got {side}")
    k, nb = meta.n_cascades, meta.resolution // side
    reached = block_field(bits, meta, side).view(k, nb, nb, nb).bool()
    dist = torch.where(reached, 0, 255).to(torch.uint8)
    for r in range(1, min(nb, 254) + 1):  # grow the occupied set by one block (Chebyshev) per round
        reached = _dilate(reached)
        new = reached & (dist == 255)
        if not bool(new.any()):
            break
        dist.masked_fill_(new, r)
    if k > 1:
        i = torch.arange(nb)
        edge = torch.minimum(i, nb - 1 - i) + 1  # 1 + blocks to the nearer face, per axis
        edge3 = torch.minimum(torch.minimum(edge[:, None, None], edge[None, :, None]), edge[None, None, :])
        dist[:-1] = torch.minimum(dist[:-1], edge3.to(torch.uint8))
    return dist.reshape(-1).contiguous()


def _march_torch(qo, qd, igd, ts, te, bits, blocks, meta: GridMeta, min_step, max_step, cone, max_n):
    """Reference marcher: one step of every ray still marching per iteration, the native kernel's step math."""
    n_rays = ts.shape[0]
    side = block_side(blocks, meta)
    res, n_casc, nb = meta.resolution, meta.n_cascades, meta.resolution // side
    hr, inv_hr = _f32(res / 2), _f32(2.0 / res)
    dt_scale = _f32(res / max(meta.half))
    f_min, f_max, f_cone = _f32(min_step), _f32(max_step), _f32(cone)
    down = torch.tensor([2.0**-k for k in range(n_casc)], dtype=torch.float32)
    up = torch.tensor([2.0**k for k in range(n_casc)], dtype=torch.float32)
    upb = up * side
    half, inv_side, zero = _f32(0.5), _f32(1.0 / side), _f32(0.0)
    lattice = float(f_cone) == 0.0
    dtc = torch.minimum(torch.maximum(zero, f_min), f_max)
    inv_dtc = 1.0 / dtc
    bits = bits.to(torch.int64)

    step = torch.zeros(n_rays, dtype=torch.int64)  # lattice index i
    t = ts.clone()  # cone mode: current t
    target = torch.full((n_rays,), -math.inf, dtype=torch.float32)
    count = torch.zeros(n_rays, dtype=torch.int64)
    t_resume = torch.empty_like(ts)
    out_r, out_t0, out_t1 = [], [], []

    def finish(rays: torch.Tensor) -> None:
        t_resume[rays] = ts[rays] + step[rays].to(torch.float32) * dtc if lattice else t[rays]

    act = torch.arange(n_rays)
    while act.numel():
        a_ts, a_te = ts[act], te[act]
        if lattice:
            t0 = a_ts + step[act].to(torch.float32) * dtc
            t1 = torch.minimum(a_ts + (step[act] + 1).to(torch.float32) * dtc, a_te)
            dt = dtc.expand_as(t0)
            valid = t0 < a_te
        else:
            t0 = t[act]
            dt = torch.minimum(torch.maximum(t0 * f_cone, f_min), f_max)
            t1 = torch.minimum(t0 + dt, a_te)
            valid = (t0 < a_te) & (t1 > t0)
        finish(act[~valid])
        act, a_ts, t0, t1, dt = act[valid], a_ts[valid], t0[valid], t1[valid], dt[valid]
        tm = (t0 + t1) * half
        a_qd = qd[act]
        q = qo[act] + a_qd * tm[:, None]
        if n_casc > 1:
            u = q.abs().amax(dim=1) * inv_hr
            e_pos = torch.frexp(u).exponent.to(torch.int64).clamp(min=0)
            e_dt = torch.frexp(dt * dt_scale).exponent.to(torch.int64)
            mip = torch.clamp(torch.maximum(e_pos, e_dt), max=n_casc - 1)
        else:
            mip = torch.zeros(act.numel(), dtype=torch.int64)
        g = q * down[mip][:, None] + hr
        bg = g * inv_side
        fb = torch.floor(bg)
        bijk = fb.to(torch.int64).clamp(0, nb - 1)
        block_dist = blocks[mip * nb**3 + (bijk[:, 0] * nb + bijk[:, 1]) * nb + bijk[:, 2]].to(torch.int64)
        block_occ = block_dist == 0
        rad = torch.where(block_occ, 0, block_dist - 1).to(torch.float32)[:, None]  # empty cube: block +- rad
        fl = torch.floor(g)
        ijk = fl.to(torch.int64).clamp(0, res - 1)
        idx = mip * res**3 + (ijk[:, 0] * res + ijk[:, 1]) * res + ijk[:, 2]
        occ = block_occ & ((bits[idx >> 3] >> (idx & 7)) & 1).bool()
        # where the ray leaves the empty cube of blocks (block empty) or the empty cell (block occupied)
        bo = block_occ[:, None]
        sel_f = torch.where(bo, fl, torch.where(a_qd > zero, fb + rad, fb - rad))
        sel_g = torch.where(bo, g, bg)
        scale = torch.where(block_occ, up[mip], upb[mip])[:, None]
        tx = (sel_f + (a_qd > zero).to(torch.float32) - sel_g) * igd[act] * scale
        tgt = tm + torch.maximum(torch.minimum(torch.minimum(tx[:, 0], tx[:, 1]), tx[:, 2]), zero)
        if lattice:
            emit = occ
            k = torch.minimum(torch.ceil((tgt - a_ts) * inv_dtc - half), _f32(1073741824.0)).to(torch.int64)
            step[act] = torch.where(occ, step[act] + 1, torch.maximum(step[act] + 1, k))
        else:
            skip = tm < target[act]
            emit = occ & ~skip
            target[act] = torch.where(skip | occ, target[act], tgt)
            t[act] = t1
        out_r.append(act[emit])
        out_t0.append(t0[emit])
        out_t1.append(t1[emit])
        count[act] += emit.to(torch.int64)
        full = count[act] >= max_n
        finish(act[full])
        act = act[~full]
    ray_indices = torch.cat(out_r) if out_r else torch.zeros(0, dtype=torch.int64)
    t0_all = torch.cat(out_t0) if out_t0 else torch.zeros(0)
    t1_all = torch.cat(out_t1) if out_t1 else torch.zeros(0)
    order = torch.sort(ray_indices, stable=True).indices
    info = torch.stack([torch.cumsum(count, 0) - count, count], dim=1)
    return ray_indices[order], t0_all[order], t1_all[order], info, t_resume


def march_rays(
    origins: torch.Tensor,
    dirs: torch.Tensor,
    t_near: torch.Tensor | float,
    t_far: torch.Tensor | float,
    bitfield: torch.Tensor,
    meta: GridMeta,
    *,
    blocks: torch.Tensor | None = None,
    min_step: float | None = None,
    max_step: float | None = None,
    cone_angle: float = 0.0,
    max_samples_per_ray: int = 1024,
    jitter: torch.Tensor | None = None,
) -> Marched:
    """March rays through the occupancy grid; see the module docstring for the exact rule.

    origins, dirs: (R, 3); t_near, t_far: (R,) or scalars; bitfield: uint8 [K res^3 / 8];
    jitter: optional (R,) in [0, 1), the fraction of the first step by which each ray's start is moved.
    blocks: `block_radius(bitfield, meta)`, when the caller keeps it (it changes only with the bitfield).
    min_step / max_step default to `meta.default_steps()`. Marching runs on the CPU; the float32
    samples are returned on the device of `origins`.
    """
    if origins.dim() != 2 or origins.shape[1] != 3 or dirs.shape != origins.shape:
        raise NgpError(f"march_rays: origins and dirs must be (R, 3), got {tuple(origins.shape)} and {tuple(dirs.shape)}")
    n_rays = origins.shape[0]
    t_near = torch.as_tensor(t_near, dtype=torch.float32).expand(n_rays)
    t_far = torch.as_tensor(t_far, dtype=torch.float32).expand(n_rays)
    if bitfield.dtype != torch.uint8 or bitfield.numel() * 8 != meta.n_cells:
        raise NgpError(
            f"march_rays: bitfield must be uint8 with {meta.n_cells // 8} bytes for {meta.n_cascades} cascade(s) "
            f"of {meta.resolution}^3, got {bitfield.dtype} with {bitfield.numel()}"
        )
    default_min, default_max = meta.default_steps()
    min_step = default_min if min_step is None else float(min_step)
    max_step = default_max if max_step is None else float(max_step)
    if not (min_step > 0 and max_step >= min_step) or cone_angle < 0:
        raise NgpError(
            f"march_rays: need 0 < min_step <= max_step and cone_angle >= 0, got {min_step}, {max_step}, {cone_angle}"
        )
    if max_samples_per_ray < 1:
        raise NgpError(f"march_rays: max_samples_per_ray must be >= 1, got {max_samples_per_ray}")
    if jitter is not None and jitter.shape != (n_rays,):
        raise NgpError(f"march_rays: jitter must be ({n_rays},), got {tuple(jitter.shape)}")
    # round the step parameters to float32 once, so both paths see the same values
    min_step, max_step, cone_angle = (float(_f32(v)) for v in (min_step, max_step, cone_angle))
    device = origins.device
    origins, dirs, t_near, t_far = origins.cpu(), dirs.cpu(), t_near.cpu(), t_far.cpu()
    jitter = None if jitter is None else jitter.cpu()
    qo, qd, igd, ts, te = _prepare(origins, dirs, t_near, t_far, meta, min_step, max_step, cone_angle, jitter)
    bits = bitfield.detach().reshape(-1).cpu().contiguous()
    blocks = block_radius(bits, meta) if blocks is None else blocks.detach().reshape(-1).cpu().contiguous()
    if blocks.dtype != torch.uint8:
        raise NgpError(f"march_rays: blocks must be uint8, got {blocks.dtype}")
    block_side(blocks, meta)
    if use_native("raymarch", qo, bits):
        from ngpkit.ops.native import load

        inv_hr, dt_scale = kernel_scales(meta)
        out = load("raymarch").march(
            qo, qd, igd, ts, te, bits, blocks, meta.resolution, meta.n_cascades, inv_hr, dt_scale,
            min_step, max_step, cone_angle, int(max_samples_per_ray),
        )  # fmt: skip
    else:
        out = _march_torch(qo, qd, igd, ts, te, bits, blocks, meta, min_step, max_step, cone_angle, max_samples_per_ray)
    ray_indices, t0, t1, packed_info, t_resume = (x.to(device) for x in out)
    return Marched(PackedSamples(ray_indices, t0, t1, packed_info), t_resume)
