"""Occupancy-grid ray marching: native vs reference (bit-identical), closed-form step patterns, skipping."""

from __future__ import annotations

import math

import pytest
import torch

from ngpkit.errors import NgpError
from ngpkit.ops import set_backend
from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.ops.raymarch import BLOCK_SIDES, GridMeta, Marched, block_radius, march_rays
from ngpkit.samplers.occupancy import pack_bits

AABB = torch.tensor([[-1.5, -1.0, -1.5], [1.5, 1.0, 1.5]])


@pytest.fixture(params=["torch", "native"])
def backend(request):
    set_backend(request.param)
    yield request.param
    set_backend("auto")


def _both(**kwargs) -> tuple[Marched, Marched]:
    out = []
    for name in ("torch", "native"):
        set_backend(name)
        try:
            out.append(march_rays(**kwargs))
        finally:
            set_backend("auto")
    return out[0], out[1]


def _rays(n: int, seed: int):
    """Random rays: some start inside the box, some outside, some miss it, some are axis-aligned."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=g) * 2.5
    origins[: n // 4] *= 0.2  # inside
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    dirs[-4:] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [0.6, 0.8, 0]])
    origins[-4:] = torch.tensor([[-3.0, 0.1, 0.2], [0.3, 3.0, -0.2], [0.1, 0.1, -3.0], [-2.0, -2.5, 0.4]])
    origins[-8:-4] = torch.tensor([10.0, 10.0, 10.0])  # these miss (pointing away or past)
    away = torch.tensor([[1.0, 0.2, 0.1], [0.0, 1.0, 0.0], [1.0, -1.0, 0.3], [0.5, 0.5, 1.0]])
    dirs[-8:-4] = torch.nn.functional.normalize(away, dim=1)
    t_near = torch.rand(n, generator=g) * 0.3
    t_far = torch.full((n,), 12.0)
    return origins, dirs, t_near, t_far, g


def _random_bits(meta: GridMeta, fraction: float, g: torch.Generator) -> torch.Tensor:
    return pack_bits(torch.rand(meta.n_cells, generator=g) < fraction)


@pytest.mark.parametrize(
    "n_cascades,res,cone,fraction,max_n",
    [
        (1, 32, 0.0, 0.1, 1024),
        (3, 16, 0.0, 0.3, 1024),
        (3, 16, 1 / 256, 0.2, 1024),
        (4, 16, 1 / 32, 0.5, 9),
        (1, 32, 0.0, 0.6, 5),
    ],
)
@pytest.mark.parametrize("jitter", [False, True])
def test_native_matches_reference(n_cascades, res, cone, fraction, max_n, jitter):
    meta = GridMeta.from_aabb(AABB, n_cascades, res)
    origins, dirs, t_near, t_far, g = _rays(200, seed=n_cascades * 10 + res + int(jitter))
    bits = _random_bits(meta, fraction, g)
    jit = torch.rand(200, generator=g) if jitter else None
    a, b = _both(origins=origins, dirs=dirs, t_near=t_near, t_far=t_far, bitfield=bits, meta=meta,
                 cone_angle=cone, max_samples_per_ray=max_n, jitter=jit)  # fmt: skip
    assert torch.equal(a.t_resume, b.t_resume)
    a, b = a.samples, b.samples
    assert a.n_samples > 100
    assert torch.equal(a.packed_info, b.packed_info)
    assert torch.equal(a.ray_indices, b.ray_indices)
    assert torch.equal(a.t0, b.t0) and torch.equal(a.t1, b.t1)  # identical math, not merely close
    counts = b.packed_info[:, 1]
    assert int(counts.max()) <= max_n
    assert bool((counts[-8:-4] == 0).all())  # the rays that miss
    assert torch.equal(b.packed_info[:, 0], torch.cumsum(counts, 0) - counts)


def _box_interval(origins, dirs, lo, hi):
    t1, t2 = (lo - origins) / dirs, (hi - origins) / dirs
    return torch.minimum(t1, t2).amax(1), torch.maximum(t1, t2).amin(1)


def test_empty_grid_gives_no_samples(backend):
    meta = GridMeta.from_aabb(AABB, 2, 16)
    origins, dirs, t_near, t_far, _ = _rays(64, seed=1)
    out = march_rays(origins, dirs, t_near, t_far, torch.zeros(meta.n_cells // 8, dtype=torch.uint8), meta).samples
    assert out.n_samples == 0 and out.packed_info.shape == (64, 2) and int(out.packed_info.abs().sum()) == 0


def test_full_grid_covers_interval_evenly(backend):
    meta = GridMeta.from_aabb(AABB, 1, 32)
    g = torch.Generator().manual_seed(3)
    origins = torch.rand(50, 3, generator=g) * 1.6 - 0.8  # inside the box
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, generator=g), dim=1)
    t_near, t_far = torch.full((50,), 0.05), torch.full((50,), 20.0)
    out = march_rays(origins, dirs, t_near, t_far, torch.full((meta.n_cells // 8,), 255, dtype=torch.uint8), meta).samples
    min_step = meta.default_steps()[0]
    _, t_exit = _box_interval(origins.double(), dirs.double(), AABB[0].double(), AABB[1].double())
    for r in range(50):
        s, c = out.packed_info[r].tolist()
        t0, t1 = out.t0[s : s + c].double(), out.t1[s : s + c].double()
        assert t0[0].item() == pytest.approx(0.05, abs=1e-6)
        assert t1[-1].item() == pytest.approx(t_exit[r].item(), abs=1e-5)  # ends exactly at the box exit
        assert torch.equal(t0[1:], t1[:-1])  # contiguous, no gaps or overlaps
        assert torch.allclose(t1[:-1] - t0[:-1], torch.full_like(t0[:-1], min_step), atol=2e-6)  # even steps
        assert 0 < (t1[-1] - t0[-1]).item() <= min_step + 1e-6
        assert c == math.ceil((t_exit[r].item() - 0.05) / min_step - 1e-4)


def test_cone_angle_steps_grow_with_t(backend):
    meta = GridMeta.from_aabb(torch.tensor([[-1.0] * 3, [1.0] * 3]), 5, 16)
    min_step, max_step = meta.default_steps()[0], 0.3
    cone = 1 / 64
    origins = torch.tensor([[-15.9, 0.01, 0.02], [0.0, 0.0, 0.0]])
    dirs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    out = march_rays(origins, dirs, 0.0, 40.0, torch.full((meta.n_cells // 8,), 255, dtype=torch.uint8), meta,
                     cone_angle=cone, max_step=max_step).samples  # fmt: skip
    for r in range(2):
        s, c = out.packed_info[r].tolist()
        t0, t1 = out.t0[s : s + c].double(), out.t1[s : s + c].double()
        dt = (t1 - t0)[:-1]
        expected = (t0[:-1] * cone).clamp(min_step, max_step)
        assert torch.allclose(dt, expected, rtol=1e-5, atol=1e-7)
        assert bool((dt[1:] >= dt[:-1] - 1e-7).all())
        assert torch.equal(t0[1:], t1[:-1])
        assert float(dt.max()) > 4 * min_step  # it really grew
    assert float((out.t1 - out.t0).max()) == pytest.approx(max_step, abs=4e-6)  # ray 0 reaches the clamp


def _compare_with_brute_force(out: PackedSamples, origins, dirs, t_near, t_far, occ, meta: GridMeta) -> tuple[int, int, int]:
    """(emitted, expected, differing) lattice steps over all rays, where expected are the steps whose
    midpoints fall in occupied cells of a single-cascade grid; asserts per ray that they differ only
    by rounding at cell faces."""
    res = meta.resolution
    min_step = torch.tensor(meta.default_steps()[0], dtype=torch.float32).double()
    lo, hi = AABB[0].double(), AABB[1].double()
    t_in, t_out = _box_interval(origins.double(), dirs.double(), lo, hi)
    emitted, expected, differ = 0, 0, 0
    for r in range(len(origins)):
        ts, te = max(t_near[r].item(), t_in[r].item()), min(t_far[r].item(), t_out[r].item())
        if ts >= te:
            continue
        i = torch.arange(int((te - ts) / min_step) + 2, dtype=torch.float64)
        t0 = ts + i * min_step
        t1 = torch.minimum(t0 + min_step, torch.tensor(te, dtype=torch.float64))
        keep = t0 < te
        t0, t1 = t0[keep], t1[keep]
        p = origins[r].double() + dirs[r].double() * ((t0 + t1) / 2)[:, None]
        ijk = ((p - lo) / (hi - lo) * res).floor().long().clamp(0, res - 1)
        hit = occ[(ijk[:, 0] * res + ijk[:, 1]) * res + ijk[:, 2]]
        s, c = out.packed_info[r].tolist()
        got = set(torch.round(out.t0[s : s + c].double() / min_step).long().tolist())
        want = set(torch.round(t0[hit] / min_step).long().tolist())
        emitted, expected, differ = emitted + len(got), expected + len(want), differ + len(got ^ want)
        assert len(got ^ want) <= 2 + len(want) // 50, r  # only face-rounding differences
    return emitted, expected, differ


def test_skipping_matches_brute_force(backend):
    """Samples are exactly the steps whose midpoints fall in occupied cells (up to rounding at cell faces)."""
    meta = GridMeta.from_aabb(AABB, 1, 32)
    origins, dirs, t_near, t_far, g = _rays(150, seed=5)
    occ = torch.rand(meta.n_cells, generator=g) < 0.15
    out = march_rays(origins, dirs, t_near, t_far, pack_bits(occ), meta).samples
    emitted, expected, _ = _compare_with_brute_force(out, origins, dirs, t_near, t_far, occ, meta)
    assert expected > 1000 and abs(emitted - expected) <= expected // 100


def test_resume_continues_the_march(backend):
    meta = GridMeta.from_aabb(AABB, 2, 16)
    origins, dirs, t_near, t_far, g = _rays(80, seed=9)
    bits = _random_bits(meta, 0.4, g)
    whole = march_rays(origins, dirs, t_near, t_far, bits, meta).samples
    stopped = march_rays(origins, dirs, t_near, t_far, bits, meta, max_samples_per_ray=7)
    first = stopped.samples
    rest = march_rays(origins, dirs, stopped.t_resume, t_far, bits, meta).samples
    assert bool((first.packed_info[:, 1] <= 7).all())
    assert torch.equal(first.packed_info[:, 1] + rest.packed_info[:, 1], whole.packed_info[:, 1])
    for r in range(80):
        s, c = whole.packed_info[r].tolist()
        s1, c1 = first.packed_info[r].tolist()
        s2, c2 = rest.packed_info[r].tolist()
        joined = torch.cat([first.t0[s1 : s1 + c1], rest.t0[s2 : s2 + c2]])
        assert torch.allclose(joined, whole.t0[s : s + c], atol=1e-5)


def test_invalid_arguments():
    meta = GridMeta.from_aabb(AABB, 1, 16)
    o, d = torch.zeros(2, 3), torch.ones(2, 3)
    bits = torch.zeros(meta.n_cells // 8, dtype=torch.uint8)
    with pytest.raises(NgpError, match="bitfield"):
        march_rays(o, d, 0.0, 1.0, bits[:-1], meta)
    with pytest.raises(NgpError, match="min_step"):
        march_rays(o, d, 0.0, 1.0, bits, meta, min_step=0.0)
    with pytest.raises(NgpError, match="origins"):
        march_rays(o[:, :2], d, 0.0, 1.0, bits, meta)
    with pytest.raises(NgpError, match="resolution"):
        GridMeta.from_aabb(AABB, 1, 30)
    with pytest.raises(NgpError, match="aabb"):
        GridMeta.from_aabb(torch.tensor([[1.0, 0, 0], [0.0, 1, 1]]), 1, 16)


def _clustered_bits(meta: GridMeta, g: torch.Generator, n_clusters: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """(occupancy [K res^3], its bitfield): a few small occupied clusters in each cascade and wide
    empty space between them, where the marcher skips whole cubes of blocks."""
    k, res = meta.n_cascades, meta.resolution
    occ = torch.zeros(k, res, res, res, dtype=torch.bool)
    for c in range(k):
        for _ in range(n_clusters):
            x, y, z = torch.randint(0, res - 6, (3,), generator=g).tolist()
            occ[c, x : x + 6, y : y + 6, z : z + 6] = torch.rand(6, 6, 6, generator=g) < 0.6
    occ = occ.reshape(-1)
    return occ, pack_bits(occ)


def _aim_at_occupied(origins: torch.Tensor, dirs: torch.Tensor, occ: torch.Tensor, meta: GridMeta,
                     g: torch.Generator) -> torch.Tensor:
    """`dirs` with every other ray turned towards a random occupied cell of cascade 0."""
    res = meta.resolution
    cells = occ[: res**3].nonzero().squeeze(1)
    pick = cells[torch.randint(0, len(cells), (len(origins) // 2,), generator=g)]
    ijk = torch.stack([pick // (res * res), (pick // res) % res, pick % res], 1).float() + 0.5
    target = AABB[0] + ijk / res * (AABB[1] - AABB[0])
    dirs = dirs.clone()
    dirs[: len(pick)] = torch.nn.functional.normalize(target - origins[: len(pick)], dim=1)
    return dirs


@pytest.mark.parametrize("side", BLOCK_SIDES)
def test_block_radius_is_the_empty_cube_around_each_block(side):
    """0 for blocks with an occupied cell, else 1 + r for the largest empty cube of blocks within r,
    which for inner cascades also stays inside the grid (brute force over every block)."""
    g = torch.Generator().manual_seed(3)
    for n_cascades in (1, 3):
        meta = GridMeta.from_aabb(AABB, n_cascades, 16 if side == 1 else 48 if side == 8 else 32)
        nb = meta.resolution // side
        occ, bits = _clustered_bits(meta, g, n_clusters=2)
        radius = block_radius(bits, meta, side).view(n_cascades, nb, nb, nb).long()
        blocks = occ.view(n_cascades, nb, side, nb, side, nb, side).any(dim=6).any(dim=4).any(dim=2)
        ijk = torch.stack(torch.meshgrid(*[torch.arange(nb)] * 3, indexing="ij"), -1).reshape(-1, 3)
        for k in range(n_cascades):
            occupied = ijk[blocks[k].reshape(-1)]
            assert 0 < len(occupied) < len(ijk)
            cheb = (ijk[:, None, :] - occupied[None]).abs().amax(dim=2).amin(dim=1)
            if k < n_cascades - 1:
                cheb = torch.minimum(cheb, 1 + torch.minimum(ijk, nb - 1 - ijk).amin(dim=1))
            assert torch.equal(radius[k].reshape(-1), cheb), (side, k)
        assert int(radius.max()) > 2  # some cubes span several blocks


def test_block_radius_of_an_empty_grid_is_the_cap():
    meta = GridMeta.from_aabb(AABB, 1, 16)
    assert torch.equal(block_radius(torch.zeros(16**3 // 8, dtype=torch.uint8), meta, 2),
                       torch.full((8**3,), 255, dtype=torch.uint8))


@pytest.mark.parametrize("side", BLOCK_SIDES)
@pytest.mark.parametrize("n_cascades,cone", [(1, 0.0), (3, 0.0), (3, 1 / 256)])
def test_native_matches_reference_on_sparse_grids(n_cascades, cone, side):
    """Identical samples where the marcher skips cubes of several blocks at once, for every block side."""
    meta = GridMeta.from_aabb(AABB, n_cascades, 64)
    origins, dirs, t_near, t_far, g = _rays(300, seed=40 + n_cascades)
    occ, bits = _clustered_bits(meta, g, n_clusters=2)
    blocks = block_radius(bits, meta, side)
    assert int(blocks.max()) > 2
    dirs = _aim_at_occupied(origins, dirs, occ, meta, g)
    a, b = _both(origins=origins, dirs=dirs, t_near=t_near, t_far=t_far, bitfield=bits, meta=meta, cone_angle=cone,
                 blocks=blocks)
    assert a.samples.n_samples > 50
    for x, y in zip((a.samples.packed_info, a.samples.ray_indices, a.samples.t0, a.samples.t1, a.t_resume),
                    (b.samples.packed_info, b.samples.ray_indices, b.samples.t0, b.samples.t1, b.t_resume)):
        assert torch.equal(x, y)


@pytest.mark.parametrize("side", BLOCK_SIDES)
def test_skipping_empty_cubes_matches_brute_force(backend, side):
    """On a sparse grid (big empty cubes skipped at once) the samples are still exactly the lattice
    steps whose midpoints fall in occupied cells, for every block side."""
    meta = GridMeta.from_aabb(AABB, 1, 64)
    origins, dirs, t_near, t_far, g = _rays(400, seed=12)
    occ, bits = _clustered_bits(meta, g, n_clusters=3)
    blocks = block_radius(bits, meta, side)
    assert int(blocks.max()) > 2
    dirs = _aim_at_occupied(origins, dirs, occ, meta, g)
    out = march_rays(origins, dirs, t_near, t_far, bits, meta, blocks=blocks).samples
    _, expected, differ = _compare_with_brute_force(out, origins, dirs, t_near, t_far, occ, meta)
    assert expected > 200 and differ <= expected // 100
