"""The two-pass march: transmittance per packed sample against its closed form, sample selection,
which samples survive compaction, and renders with compaction against renders of every sample."""

from __future__ import annotations

import math

import pytest
import torch

from ngpkit.ops.composite import composite_torch, packed_info_from_indices, transmittance
from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.ops.raymarch import Marched
from ngpkit.render.packed import SplitField, render_packed, sample_points, visible_samples
from ngpkit.render.rounds import RoundMarch, render_rounds, visible_samples_in_rounds
from ngpkit.samplers import OccupancyGrid


def packed(counts: list[int], generator: torch.Generator, step: float = 0.05) -> PackedSamples:
    ray_indices = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    t0 = torch.cat([torch.arange(c, dtype=torch.float32) * step for c in counts])
    info = packed_info_from_indices(ray_indices, len(counts))
    return PackedSamples(ray_indices, t0, t0 + step, info)


def test_transmittance_is_the_exclusive_product_per_ray():
    g = torch.Generator().manual_seed(0)
    samples = packed([5, 0, 3, 7], g)
    sigma = torch.rand(samples.n_samples, generator=g) * 20
    trans = transmittance(sigma, samples.deltas, samples.ray_indices, samples.packed_info)
    for start, count in samples.packed_info.tolist():
        tau = 0.0
        for s in range(start, start + count):
            assert math.isclose(float(trans[s]), math.exp(-tau), rel_tol=1e-5)
            tau += float(sigma[s] * samples.deltas[s])
    # the same transmittance the compositing reference weights with
    w = composite_torch(sigma, torch.zeros(samples.n_samples, 3), samples.deltas, samples.t_mids,
                        samples.ray_indices, 4, 0.0).weights
    torch.testing.assert_close(w, trans * -torch.expm1(-sigma * samples.deltas))


def test_select_keeps_rays_and_repacks():
    g = torch.Generator().manual_seed(1)
    samples = packed([4, 2, 5], g)
    keep = torch.tensor([1, 0, 1, 1, 0, 0, 1, 0, 0, 1, 1], dtype=torch.bool)
    picked = samples.select(keep)
    assert picked.n_rays == 3 and picked.n_samples == 6
    assert picked.packed_info.tolist() == [[0, 3], [3, 0], [3, 3]]
    torch.testing.assert_close(picked.t0, samples.t0[keep])
    by_position = samples.select(keep.nonzero().squeeze(1))  # the positions instead of the mask: the same samples
    for a, b in zip((picked.ray_indices, picked.t0, picked.t1, picked.packed_info),
                    (by_position.ray_indices, by_position.t0, by_position.t1, by_position.packed_info)):
        assert torch.equal(a, b)


def test_visible_samples_drop_low_alpha_and_occluded_ones():
    samples = packed([6], torch.Generator(), step=0.1)
    # free space, a faint sample, a wall, then samples behind the wall
    sigma = torch.tensor([0.0, 0.05, 1000.0, 5.0, 5.0, 5.0])
    origins, dirs = torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]])

    def density(points):  # the density of the sample each point is the midpoint of
        return sigma[torch.round(points[:, 0] / 0.1 - 0.5).long()]

    kept = visible_samples(density, origins, dirs, samples, alpha_threshold=1e-2)
    torch.testing.assert_close(kept.t0, torch.tensor([0.2]))  # alpha(0.05 * 0.1) = 0.005 < 1e-2; T after the wall ~0
    everything = visible_samples(density, origins, dirs, samples, alpha_threshold=0.0, transmittance_threshold=0.0)
    assert everything.n_samples == 6
    half_opaque = visible_samples(density, origins, dirs, samples, alpha_threshold=0.0,
                                  transmittance_in=torch.tensor([1e-5]))
    assert half_opaque.n_samples == 0  # the ray was already opaque before this round


def lattice_march(step: float = 0.1):
    """A march_fn over free space: k samples of `step` from each ray's start, up to its far end."""
    def march(origins, dirs, t_near, t_far, k, jitter):
        starts = t_near + (0.0 if jitter is None else jitter * step)
        t0 = starts[:, None] + torch.arange(k, dtype=torch.float32) * step
        inside = t0 < t_far[:, None]
        counts = inside.sum(dim=1)
        ray_indices = torch.arange(len(t0)).repeat_interleave(counts)
        t0 = t0[inside]
        t1 = torch.minimum(t0 + step, t_far[ray_indices])
        resume = starts + counts.to(torch.float32) * step
        return Marched(PackedSamples(ray_indices, t0, t1, packed_info_from_indices(ray_indices, len(counts))), resume)

    return march


def test_the_round_march_retires_rays_that_end_are_opaque_or_full():
    """Rounds of k samples from where each ray stopped: a ray leaves once its march ends (fewer
    than k), once a round leaves it opaque, or at max_samples_per_ray; one with nothing to march
    never comes; an unattenuated round keeps the transmittance; only the first round is jittered."""
    t_near = torch.tensor([0.0, 0.0, 0.0, 2.0])
    t_far = torch.tensor([10.0, 0.55, 10.0, 1.0])  # ray 1 ends in round 2, ray 3 has nothing to march
    jitter = torch.full((4,), 0.5)
    march = RoundMarch(lattice_march(), torch.zeros(4, 3), torch.ones(4, 3), t_near, t_far, round_samples=4,
                       max_samples_per_ray=10, jitter=jitter)
    seen = []
    for step in march:
        seen.append((step.rays.tolist(), step.samples.packed_info[:, 1].tolist()))
        if len(seen) == 1:
            step.attenuate(torch.tensor([1.0, 1.0, 1e-5]))  # ray 2 turns opaque
    assert seen == [([0, 1, 2], [4, 4, 4]), ([0, 1], [4, 1]), ([0], [2])]  # 4 + 4 + 2 = max_samples_per_ray
    torch.testing.assert_close(march.transmittance, torch.tensor([1.0, 1.0, 1e-5, 1.0]))
    torch.testing.assert_close(march.t_resume, torch.tensor([1.05, 0.55, 0.45, 2.0]))  # the first start jittered
    shared = RoundMarch(lattice_march(), torch.zeros(4, 3), torch.ones(4, 3), 0.0, 10.0, round_samples=16,
                        max_samples_per_ray=64, samples_per_round=8)
    assert [step.samples.packed_info[0, 1].item() for step in shared][:2] == [2, 2]  # 8 samples over 4 live rays


def ball(radius: float = 0.3, value: float = 400.0):
    def field(points, dirs):
        inside = (points - 0.5).norm(dim=1) < radius
        sigma = torch.where(inside, torch.full_like(points[:, 0], value), torch.zeros_like(points[:, 0]))
        return sigma, torch.sigmoid(points * 3.0)

    return field


def ball_scene(seed: int, spread: float):
    """(grid, field, march, origins, dirs, generator): the ball's occupancy grid and 300 rays
    towards it from z = -1, their origins spread over `spread` in x and y."""
    grid = OccupancyGrid(torch.tensor([[0.0] * 3, [1.0] * 3]), resolution=32, warmup_steps=0)
    field = ball()
    grid.update(0, lambda p: field(p, p)[0], force=True)
    g = torch.Generator().manual_seed(seed)
    origins = torch.tensor([0.5, 0.5, -1.0]) + (torch.rand(300, 3, generator=g) - 0.5) * torch.tensor([spread] * 2 + [0.0])
    dirs = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 1.0]) + 0.1 * torch.randn(300, 3, generator=g), dim=1)
    march = lambda o, d, tn, tf, k, j: grid.march(o, d, tn, tf, max_samples_per_ray=k)  # noqa: E731
    return grid, field, march, origins, dirs, g


def test_rounds_with_compaction_match_the_full_render():
    """Rounds that shade only the visible samples (the geometry once per sample, the colour on
    the visible ones) give the render of every sample, and so does one differentiable pass over
    the visible samples of one march."""
    grid, field, march, origins, dirs, _ = ball_scene(seed=2, spread=0.8)
    white = torch.ones(3)
    colored = []

    def color(features, dirs):
        colored.append(features.shape[0])
        return torch.sigmoid(features * 3.0)

    split = SplitField(geometry=lambda p: (field(p, p)[0], p), color=color)
    full = render_rounds(split, march, origins, dirs, 0.0, 3.0, background=white, transmittance_threshold=0.0)
    colored.clear()
    compacted = render_rounds(split, march, origins, dirs, 0.0, 3.0, background=white)
    torch.testing.assert_close(compacted.rgb, full.rgb, atol=2e-4, rtol=0)
    torch.testing.assert_close(compacted.opacity, full.opacity, atol=2e-4, rtol=0)
    assert compacted.n_samples < 0.5 * full.n_samples  # the samples behind the ball's front are not shaded
    assert compacted.n_samples == sum(colored)  # the colour half sees the visible samples only
    whole = render_rounds(SplitField.of(field), march, origins, dirs, 0.0, 3.0, background=white)
    torch.testing.assert_close(whole.rgb, compacted.rgb, atol=1e-6, rtol=0)
    # a differentiable render of only the visible samples of one pass gives the same colours too
    samples = grid.march(origins, dirs, torch.zeros(300), torch.full((300,), 3.0), max_samples_per_ray=1024).samples
    visible = visible_samples(lambda p: field(p, p)[0], origins, dirs, samples, alpha_threshold=0.0)
    torch.testing.assert_close(render_packed(field, origins, dirs, visible, background=white).rgb, full.rgb,
                               atol=2e-4, rtol=0)


@pytest.mark.parametrize("warped", [False, True])
def test_rounds_colour_by_ray_is_the_colour_per_sample(warped):
    """A field that colours by ray (`SplitField.color_by_ray`: each visible sample's features with
    its ray's direction, one direction per ray that has visible samples) renders what the colour
    of each sample with its direction renders; with `view_dirs` (rays marched in a warped space)
    both see those directions."""
    _, field, march, origins, dirs, g = ball_scene(seed=3, spread=1.2)
    view_dirs = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=1) if warped else None
    geometry = lambda p: (field(p, p)[0], p)  # noqa: E731
    seen_rays = []

    def by_ray(features, ray_dirs, ray_of):
        seen_rays.append((ray_dirs.shape[0], torch.unique(ray_of).numel()))
        return torch.sigmoid(features * 3.0 + ray_dirs.index_select(0, ray_of))

    per_sample = render_rounds(SplitField(geometry, lambda f, d: torch.sigmoid(f * 3.0 + d)), march, origins, dirs,
                               0.0, 3.0, background=torch.ones(3), view_dirs=view_dirs)
    grouped = render_rounds(SplitField(geometry, lambda f, d: torch.zeros_like(f), by_ray), march, origins, dirs,
                            0.0, 3.0, background=torch.ones(3), view_dirs=view_dirs)
    torch.testing.assert_close(grouped.rgb, per_sample.rgb, atol=0, rtol=0)
    torch.testing.assert_close(grouped.depth, per_sample.depth, atol=0, rtol=0)
    assert seen_rays and all(rows == used for rows, used in seen_rays)  # only the rays with visible samples
    assert 0.05 < float(per_sample.opacity.mean()) < 0.95  # rays that hit the ball and rays that miss it


def test_visible_samples_in_rounds_are_those_of_one_pass_without_marching_behind_opaque_points():
    """Rounds that stop opaque rays keep the samples one pass keeps (up to the lattice's rounding
    where rays resume), march far fewer behind the ball's front, apply the chosen threshold to
    every marched sample's alpha, and jitter only the first round."""
    grid = OccupancyGrid(torch.tensor([[0.0] * 3, [1.0] * 3]), resolution=32, warmup_steps=0)
    field = ball()
    density = lambda p: field(p, p)[0]  # noqa: E731
    grid.update(0, density, force=True)
    g = torch.Generator().manual_seed(4)
    n = 300
    origins = torch.tensor([0.5, 0.5, -1.0]) + (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([0.8, 0.8, 0.0])
    dirs = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 1.0]) + 0.1 * torch.randn(n, 3, generator=g), dim=1)
    t_near, t_far, jitter = torch.zeros(n), torch.full((n,), 3.0), torch.rand(n, generator=g)
    one = grid.march(origins, dirs, t_near, t_far, jitter=jitter, max_samples_per_ray=1024).samples
    expected = visible_samples(density, origins, dirs, one, alpha_threshold=1e-2)
    seen, jitters = [], []

    def march(o, d, tn, tf, k, j):
        jitters.append(j)
        return grid.march(o, d, tn, tf, jitter=j, max_samples_per_ray=k)

    def threshold(alpha):
        seen.append(alpha)
        return 1e-2

    asked = []

    def recorded_density(points):
        asked.append(points)
        return density(points)

    rounds, marched, sources = visible_samples_in_rounds(march, recorded_density, origins, dirs, t_near, t_far,
                                                         jitter=jitter, round_samples=8, max_samples_per_ray=1024,
                                                         alpha_threshold=threshold)
    # `sources` points each visible sample at the marched point density_fn was asked for
    assert torch.equal(torch.cat(asked)[sources], sample_points(origins, dirs, rounds)[0])
    assert len(jitters) > 2 and torch.equal(jitters[0], jitter) and all(j is None for j in jitters[1:])
    assert len(seen) == 1 and seen[0].numel() == marched
    assert marched < 0.5 * one.n_samples  # the samples behind the ball's front are not marched
    assert expected.n_samples > 500 and abs(rounds.n_samples - expected.n_samples) <= expected.n_samples // 200
    assert torch.equal(rounds.packed_info[:, 1] > 0, expected.packed_info[:, 1] > 0)
    ordered = torch.all(rounds.ray_indices[1:] >= rounds.ray_indices[:-1])
    inside = rounds.t0[1:] > rounds.t0[:-1]
    same_ray = rounds.ray_indices[1:] == rounds.ray_indices[:-1]
    assert ordered and bool(inside[same_ray].all())  # packed by ray, ordered along each ray
    white = torch.ones(3)
    torch.testing.assert_close(render_packed(field, origins, dirs, rounds, background=white).rgb,
                               render_packed(field, origins, dirs, expected, background=white).rgb, atol=2e-3, rtol=0)
