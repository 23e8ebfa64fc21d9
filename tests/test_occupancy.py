"""Occupancy grid updates (EMA, threshold, cascades, unseen cells) and rendering through it."""

from __future__ import annotations

import math

import pytest
import torch

from ngpkit.errors import NgpError
from ngpkit.render.packed import SplitField, render_packed, sample_points
from ngpkit.render.rounds import render_rounds
from ngpkit.samplers import OccupancyGrid, pack_bits

CUBE = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def ball_density(radius: float, value: float = 100.0, center=(0.2, -0.1, 0.0)):
    c = torch.tensor(center)
    return lambda x: torch.where((x - c).norm(dim=1) < radius, torch.full_like(x[:, 0], value), torch.zeros_like(x[:, 0]))


def _cell_distance_bounds(grid: OccupancyGrid, center) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest and farthest distance from `center` to each cell's box."""
    cells = torch.arange(grid.meta.n_cells)
    mid = grid.cell_points(cells)
    k = cells // grid.meta.resolution**3
    half = torch.tensor(grid.meta.half) / grid.meta.resolution * (2.0 ** k.float())[:, None]
    d = (mid - torch.tensor(center)).abs()
    near = (d - half).clamp(min=0).norm(dim=1)
    far = (d + half).norm(dim=1)
    return near, far


def test_pack_bits_layout():
    occ = torch.zeros(24, dtype=torch.bool)
    occ[[0, 3, 8, 23]] = True
    assert pack_bits(occ).tolist() == [0b1001, 0b1, 0b10000000]


def test_warmup_update_marks_ball_cells():
    grid = OccupancyGrid(CUBE, n_cascades=1, resolution=32)
    assert grid.occupancy_fraction() == 1.0  # everything occupied before the first update
    assert grid.update(0, ball_density(0.5), force=False)
    near, far = _cell_distance_bounds(grid, (0.2, -0.1, 0.0))
    occ = grid.occupancy
    assert bool(occ[far < 0.5].all())  # cells entirely inside are occupied
    assert not bool(occ[near > 0.5].any())  # cells entirely outside are empty
    assert 0.0 < grid.occupancy_fraction() < 0.1
    assert torch.equal(grid.bitfield, pack_bits(occ))
    assert not grid.update(5, ball_density(0.5))  # not an update step


def test_ema_decay_and_threshold():
    grid = OccupancyGrid(CUBE, n_cascades=1, resolution=16, mean_clamp=False, threshold=0.01)
    step = grid.min_step
    value = 0.02 / step  # optical thickness 0.02 inside the ball
    grid.update(0, ball_density(0.6, value), force=True)
    inside = grid.occupancy.clone()
    assert inside.any()
    dens = grid.density.clone()
    grid.update(16, lambda x: torch.zeros(x.shape[0]), force=True)
    assert torch.allclose(grid.density, dens * 0.95)
    assert torch.equal(grid.occupancy, inside)  # 0.019 > 0.01
    for s in range(32, 16 * 16, 16):
        grid.update(s, lambda x: torch.zeros(x.shape[0]), force=True)
    n = 15  # 0.02 * 0.95^n <= 0.01 from n = 14 on
    assert torch.allclose(grid.density, dens * 0.95**n, rtol=1e-5)
    assert not grid.occupancy.any()
    grid.update(17, ball_density(0.6, value), force=True)  # still warm-up: every cell; fresh values win again
    _, far = _cell_distance_bounds(grid, (0.2, -0.1, 0.0))
    full = far < 0.6
    assert full.any() and bool(grid.occupancy[full].all())
    assert torch.allclose(grid.density[full], torch.full((int(full.sum()),), value), rtol=1e-6)


def test_mean_clamped_threshold():
    """Instant-NGP's rule: threshold = min(0.01, mean thickness); low but above-mean cells stay occupied."""
    grid = OccupancyGrid(CUBE, n_cascades=1, resolution=16)
    low = 0.002 / grid.min_step  # thickness 0.002 < 0.01
    grid.update(0, ball_density(0.5, low), force=True)
    near, far = _cell_distance_bounds(grid, (0.2, -0.1, 0.0))
    assert bool(grid.occupancy[far < 0.5].all()) and not bool(grid.occupancy[near > 0.5].any())
    grid.mean_clamp = False
    grid.update(16, ball_density(0.5, low), force=True)
    assert not grid.occupancy.any()


def test_sampling_after_warmup():
    grid = OccupancyGrid(CUBE, n_cascades=2, resolution=16, warmup_steps=32, samples_fraction=0.25)
    calls = []

    def density(x):
        calls.append(x.clone())
        return torch.zeros(x.shape[0]) + 1.0 / grid.min_step * (x.norm(dim=1) < 0.5)

    grid.update(0, density)
    warm = torch.cat(calls)
    own = 16**3 + (16**3 - 8**3)
    assert warm.shape == (own, 3)  # every own cell once
    # no point of the coarse cascade falls inside the fine cascade's box
    assert int(((warm.abs() < 1.0).all(dim=1)).sum()) == 16**3
    assert bool((warm.abs() <= 2.0).all())
    calls.clear()
    grid.update(32, density)
    later = torch.cat(calls)
    m = int(0.25 * 2 * 16**3)
    uniform_kept = own / (2 * 16**3) * m
    assert abs(later.shape[0] - (uniform_kept + m)) < 0.1 * m  # uniform (minus duplicates' rejections) + occupied
    occupied_points = later[-m:]
    assert bool((occupied_points.norm(dim=1) < 0.5 + 0.25).all())  # drawn from occupied cells


def test_coarse_cascade_pools_the_fine_one():
    grid = OccupancyGrid(CUBE, n_cascades=3, resolution=16)
    grid.update(0, ball_density(0.3, center=(0.7, 0.7, 0.7)), force=True)
    res = 16
    occ = grid.occupancy.view(3, res, res, res)
    for k in (1, 2):
        inner = occ[k, 4:12, 4:12, 4:12]
        pooled = occ[k - 1].view(8, 2, 8, 2, 8, 2).any(5).any(3).any(1)
        assert torch.equal(inner, pooled)
    assert occ[1, 4:12, 4:12, 4:12].any() and occ[2, 4:12, 4:12, 4:12].any()


def test_mark_unseen():
    grid = OccupancyGrid(CUBE, n_cascades=1, resolution=64)
    c2w = torch.eye(4)[None].clone()
    c2w[0, :3, 3] = torch.tensor([0.0, 0.0, 3.0])  # looks along -z at the cube, narrow field of view
    marked = grid.mark_unseen(c2w, 400.0, 400.0, 50.0, 50.0, 100, 100)
    assert 0 < marked < grid.meta.n_cells
    points = grid.cell_points(torch.arange(grid.meta.n_cells))
    seen = grid.seen.clone()
    assert int((~seen).sum()) == marked
    assert bool(seen[(points[:, :2].abs() < 0.2).all(dim=1)].all())  # the central column is seen
    assert not bool(seen[(points[:, :2].abs() > 0.8).all(dim=1)].any())  # the far corners are not
    asked = []

    def density(x):
        asked.append(x)
        return torch.full((x.shape[0],), 1e3)

    grid.update(0, density, force=True)
    assert torch.equal(grid.occupancy, seen)  # unseen cells never become occupied
    assert sum(len(x) for x in asked) == int(seen.sum())  # ... and are never evaluated
    b = OccupancyGrid(CUBE, n_cascades=1, resolution=64)
    b.load_state_dict(grid.state_dict())
    assert torch.equal(b.seen, seen)


def test_state_dict_roundtrip():
    a = OccupancyGrid(CUBE, n_cascades=2, resolution=8)
    a.update(0, ball_density(0.6), force=True)
    b = OccupancyGrid(CUBE, n_cascades=2, resolution=8)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.bitfield, b.bitfield) and torch.equal(a.density, b.density)


def test_occupied_box_encloses_exactly_the_occupied_cells():
    grid = OccupancyGrid(CUBE, n_cascades=2, resolution=16)
    assert torch.allclose(grid.occupied_box(), torch.tensor([[-2.0] * 3, [2.0] * 3]))  # all occupied at first
    occupancy = torch.zeros(2, 16, 16, 16, dtype=torch.bool)
    occupancy[0, 3, 5, 7] = occupancy[0, 9, 6, 8] = True  # cascade 0 covers [-1, 1]^3 in cells of 1/8
    grid.occupancy.copy_(occupancy.reshape(-1))
    lo, hi = grid.occupied_box()
    assert torch.allclose(lo, torch.tensor([3, 5, 7]) / 8 - 1.0) and torch.allclose(hi, torch.tensor([10, 7, 9]) / 8 - 1.0)
    occupancy[1, 0, 15, 2] = True  # cascade 1: [-2, 2]^3 in cells of 1/4
    grid.occupancy.copy_(occupancy.reshape(-1))
    lo, hi = grid.occupied_box()
    assert torch.allclose(lo, torch.tensor([-2.0, 5 / 8 - 1, -1.5])) and torch.allclose(hi, torch.tensor([10 / 8 - 1, 2.0, 9 / 8 - 1]))
    grid.occupancy.zero_()
    assert grid.occupied_box() is None


def test_block_radius_follows_the_bitfield():
    grid = OccupancyGrid(CUBE, n_cascades=1, resolution=32)
    assert int(grid.block_radius().max()) == 0  # all occupied at first
    grid.update(0, ball_density(0.2, center=(0.5, 0.5, 0.5)), force=True)
    radius = grid.block_radius()
    assert int(radius.max()) >= 2 and int((radius == 0).sum()) >= 1
    b = OccupancyGrid(CUBE, n_cascades=1, resolution=32)
    b.load_state_dict(grid.state_dict())
    assert torch.equal(b.block_radius(), radius)  # recomputed after the load


def test_marching_at_a_stricter_threshold_is_marching_a_grid_with_that_threshold():
    """grid.march(threshold=t) walks exactly the cells a grid of threshold t keeps (a ball of faint
    density around a dense core: the stricter grid drops the shell), and follows later updates."""
    def density(x):
        r = (x - torch.tensor([0.1, 0.0, -0.1])).norm(dim=1)
        return torch.where(r < 0.2, 500.0, torch.where(r < 0.5, 15.0, 0.0))

    grids = [OccupancyGrid(CUBE, resolution=32, threshold=t, mean_clamp=False) for t in (0.01, 0.1)]
    for grid in grids:
        torch.manual_seed(0)  # the same jittered points in both grids' cells
        grid.update(0, density, force=True)
    lenient, strict = grids
    assert int(strict.occupancy.sum()) < 0.5 * int(lenient.occupancy.sum())  # the faint shell is gone
    g = torch.Generator().manual_seed(6)
    origins = torch.tensor([0.0, 0.0, -3.0]) + 0.6 * (torch.rand(200, 3, generator=g) - 0.5)
    dirs = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 1.0]) + 0.2 * torch.randn(200, 3, generator=g), dim=1)
    near, far = torch.zeros(200), torch.full((200,), 6.0)
    for a, b in [(lenient.march(origins, dirs, near, far, threshold=0.1), strict.march(origins, dirs, near, far)),
                 (lenient.march(origins, dirs, near, far, threshold=0.01), lenient.march(origins, dirs, near, far))]:
        a, b = a.samples, b.samples
        assert a.n_samples > 100 and torch.equal(a.ray_indices, b.ray_indices) and torch.equal(a.t0, b.t0)
    before = lenient.march(origins, dirs, near, far, threshold=0.1).samples.n_samples
    lenient.update(1, lambda x: torch.where(density(x) > 0, 500.0, 0.0), force=True)  # the shell turns dense
    assert lenient.march(origins, dirs, near, far, threshold=0.1).samples.n_samples > before


def test_bad_arguments():
    with pytest.raises(NgpError, match="decay"):
        OccupancyGrid(CUBE, decay=1.5)
    grid = OccupancyGrid(CUBE, resolution=8)
    with pytest.raises(NgpError, match="density_fn"):
        grid.update(0, lambda x: torch.zeros(3), force=True)


# --- rendering through the grid -------------------------------------------------------------------------


def _ball_field(radius: float, sigma: float, color=(0.9, 0.3, 0.1)):
    col = torch.tensor(color)

    def field(points, dirs):
        inside = points.norm(dim=1) < radius
        density = torch.where(inside, torch.full_like(points[:, 0], sigma), torch.zeros_like(points[:, 0]))
        return density, col.expand(len(points), 3)

    return field


def _front_rays(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand(n, 2, generator=g) - 0.5) * 1.2
    origins = torch.cat([xy, torch.full((n, 1), 3.0)], dim=1)
    dirs = torch.tensor([0.0, 0.0, -1.0]).expand(n, 3).contiguous()
    return origins, dirs


def test_render_packed_ball_closed_form():
    """A uniform ball of density sigma: opacity = 1 - exp(-sigma * chord); the grid skips the empty space."""
    radius, sigma = 0.5, 4.0
    grid = OccupancyGrid(CUBE, resolution=64)
    cell_diagonal = math.sqrt(3) * 2 / 64  # inflate, so that every cell touching the ball is occupied
    grid.update(0, lambda x: torch.where(x.norm(dim=1) < radius + cell_diagonal, 1e3, 0.0), force=True)
    origins, dirs = _front_rays(300)
    samples = grid.march(origins, dirs, 0.0, 10.0).samples
    field = _ball_field(radius, sigma)
    out = render_packed(field, origins, dirs, samples, background=torch.ones(3), transmittance_threshold=0.0)
    r2 = (origins[:, :2] ** 2).sum(1)
    chord = 2 * torch.sqrt((radius**2 - r2).clamp(min=0))
    expected = 1 - torch.exp(-sigma * chord)
    assert torch.allclose(out.opacity, expected, atol=2 * sigma * grid.min_step)  # quadrature at the boundary
    assert torch.allclose(out.rgb, torch.tensor([0.9, 0.3, 0.1]) * expected[:, None] + (1 - expected)[:, None], atol=0.03)
    points, _ = sample_points(origins, dirs, samples)
    assert bool((points.norm(dim=1) < radius + 2 * math.sqrt(3) * 2 / 64).all())  # only near the ball
    hit = r2 < radius**2
    depth = out.depth[hit] / out.opacity[hit]
    assert bool((depth > 3 - radius - 0.02).all() and (depth < 3).all())


def test_render_packed_gradients_reach_the_field():
    grid = OccupancyGrid(CUBE, resolution=32)
    origins, dirs = _front_rays(64, seed=1)
    samples = grid.march(origins, dirs, 0.0, 10.0).samples
    log_sigma = torch.zeros(1, requires_grad=True)
    color = torch.full((3,), 0.5, requires_grad=True)
    out = render_packed(lambda p, d: (log_sigma.exp().expand(len(p)), color.expand(len(p), 3)), origins, dirs, samples)
    (out.rgb.sum() + out.depth.sum()).backward()
    assert log_sigma.grad is not None and float(log_sigma.grad.abs()) > 0 and float(color.grad.abs().sum()) > 0


@pytest.mark.parametrize("threshold", [0.0, 1e-4])
def test_render_rounds_matches_full_render(threshold):
    radius, sigma = 0.6, 30.0
    grid = OccupancyGrid(CUBE, resolution=32)
    grid.update(0, lambda x: torch.where(x.norm(dim=1) < radius + 0.11, 1e3, 0.0), force=True)
    origins, dirs = _front_rays(400, seed=2)
    field = _ball_field(radius, sigma)
    black = torch.zeros(3)
    samples = grid.march(origins, dirs, 0.0, 10.0).samples
    full = render_packed(field, origins, dirs, samples, background=black, transmittance_threshold=threshold)
    march = lambda o, d, tn, tf, n, j: grid.march(o, d, tn, tf, max_samples_per_ray=n)  # noqa: E731
    rounds = render_rounds(SplitField.of(field), march, origins, dirs, 0.0, 10.0, background=black,
                           samples_per_round=800, transmittance_threshold=threshold)
    assert torch.allclose(rounds.rgb, full.rgb, atol=2e-4)
    assert torch.allclose(rounds.opacity, full.opacity, atol=2e-4)
    assert torch.allclose(rounds.depth, full.depth, atol=2e-3)
    if threshold > 0:
        assert rounds.n_samples < 0.5 * full.n_samples  # early termination skipped most of the ball
    else:
        assert abs(rounds.n_samples - full.n_samples) <= full.n_samples // 1000
