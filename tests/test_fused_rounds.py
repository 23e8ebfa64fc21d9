"""The native renderer in rounds (`render_rounds_fused`, csrc/grid_render.cpp) against its
reference, `render_rounds` over the same field's halves and the same march, on fresh random fields
and occupancy grids: the same samples shaded, the same pixels up to float32 rounding."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from ngpkit.cameras import ray_aabb
from ngpkit.errors import NgpError
from ngpkit.fields.ngp import NgpField
from ngpkit.ops.grid_render import HashField, render_grid_rounds
from ngpkit.ops.native import load
from ngpkit.ops.raymarch import GridMarch, GridMeta, block_radius, march_rays
from ngpkit.render.fused_rounds import render_rounds_fused, renders_fused
from ngpkit.render.packed import SplitField
from ngpkit.render.rounds import render_rounds
from ngpkit.render.shading import color_by_ray


@pytest.fixture(scope="module", autouse=True)
def built():
    assert load("grid_render") is not None, "the native extension failed to build"


def random_grid(seed: int, n_cascades: int, occupied: float, cone: float) -> GridMarch:
    generator = torch.Generator().manual_seed(seed)
    meta = GridMeta.from_aabb(torch.tensor([[0.0] * 3, [1.0] * 3]), n_cascades=n_cascades, resolution=32)
    cells = (torch.rand(meta.n_cells, generator=generator) < occupied).view(-1, 8).to(torch.uint8)
    bits = (cells << torch.arange(8, dtype=torch.uint8)).sum(1).to(torch.uint8)
    min_step, max_step = meta.default_steps()
    return GridMarch(bits, block_radius(bits, meta), meta, min_step, max_step, cone)


def random_field(seed: int, appearance_dim: int, domain_scale: float, density_gain: float) -> NgpField:
    torch.manual_seed(seed)
    field = NgpField(n_levels=8, log2_T=14, n_max=128, appearance_dim=appearance_dim, domain_scale=domain_scale)
    with torch.no_grad():
        field.encoding.table.mul_(density_gain)  # from faint to opaque within a few samples
    return field


def random_rays(seed: int, n: int) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(seed)
    origins = torch.rand(n, 3, generator=generator) * 0.2 - 0.3
    dirs = torch.nn.functional.normalize(torch.rand(n, 3, generator=generator) + 0.3, dim=1)
    t_near = torch.rand(n, generator=generator) * 0.2
    t_far = torch.full((n,), 3.0)
    t_far[: n // 10] = t_near[: n // 10]  # rays with nothing to march
    return origins, dirs, t_near, t_far


def reference(field: NgpField, march: GridMarch, origins, dirs, t_near, t_far, appearance, **options):
    def march_fn(o, d, tn, tf, k, jitter):
        return march_rays(o, d, tn, tf, march.bits, march.meta, blocks=march.blocks, min_step=march.min_step,
                          max_step=march.max_step, cone_angle=march.cone_angle, max_samples_per_ray=k,
                          jitter=jitter)

    def color(h, d):
        return field.color(h, d, None if appearance is None else appearance.expand(h.shape[0], -1))

    split = SplitField(field.geometry, color, lambda h, d, ray_of: color_by_ray(field, h, d, ray_of, appearance))
    options = {"samples_per_round": 1 << 19, "max_steps_per_round": 4, **options}  # the fused rounds' defaults
    return render_rounds(split, march_fn, origins, dirs, t_near, t_far, **options)


CASES = [  # (appearance_dim, domain_scale, cascades, cone, density gain, options)
    (0, 1.0, 1, 0.0, 200.0, {}),
    (0, 1.0, 1, 0.0, 200.0, {"samples_per_round": 1 << 18, "max_steps_per_round": 16}),
    (0, 1.0, 1, 0.0, 20.0, {"alpha_threshold": 1e-3}),
    (4, 2.0, 2, 1 / 256, 200.0, {"samples_per_round": 4096, "max_steps_per_round": 4}),
    (0, 2.0, 2, 0.0, 200.0, {"samples_per_round": 1000, "max_samples_per_ray": 40}),
    (3, 1.0, 1, 1 / 256, 50.0, {"transmittance_threshold": 0.2, "max_steps_per_round": 3}),
]


@pytest.mark.parametrize("case", range(len(CASES)))
@torch.no_grad()
def test_fused_rounds_render_the_reference_pixels(case):
    appearance_dim, domain_scale, cascades, cone, gain, options = CASES[case]
    field = random_field(case, appearance_dim, domain_scale, gain)
    march = random_grid(case, cascades, 0.4, cone)
    origins, dirs, t_near, t_far = random_rays(case, 2000)
    appearance = torch.randn(appearance_dim) if appearance_dim else None
    background = torch.rand(3)
    assert renders_fused(field)
    want = reference(field, march, origins, dirs, t_near, t_far, appearance, background=background, **options)
    got = render_rounds_fused(field, march, origins, dirs, t_near, t_far, appearance=appearance,
                              background=background, **options)
    assert want.n_samples > 1000, "the case must shade samples"
    assert 0.05 < float(want.opacity.mean()) < 0.99, "the case must have rays of every opacity"
    assert got.n_samples == want.n_samples
    torch.testing.assert_close(got.rgb, want.rgb, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.depth, want.depth, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.opacity, want.opacity, rtol=0, atol=1e-5)


@torch.no_grad()
def test_fused_rounds_cut_the_rays_to_the_occupied_box():
    """The box cut inside the native call is `ray_aabb`'s (GridSampling._clip_to_occupied): the
    same samples as the reference marching the rays cut in Python; rays that miss it march nothing."""
    field = random_field(5, 0, 1.0, 200.0)
    march = random_grid(5, 1, 0.4, 0.0)
    origins, dirs, t_near, t_far = random_rays(5, 2000)
    dirs[:50, 0] = 0.0  # a zero component: that slab is all or nothing
    dirs = torch.nn.functional.normalize(dirs, dim=1)
    box = torch.tensor([[0.2, 0.1, 0.3], [0.7, 0.9, 0.8]])
    b_near, b_far, hit = ray_aabb(origins, dirs, box[0], box[1])
    cut_near = torch.maximum(t_near, b_near)
    cut_far = torch.maximum(torch.where(hit, torch.minimum(t_far, b_far), cut_near), cut_near)
    want = reference(field, march, origins, dirs, cut_near, cut_far, None)
    got = render_rounds_fused(field, march, origins, dirs, t_near, t_far, box=box)
    assert 0 < int(hit.sum()) < 2000 and want.n_samples > 1000
    assert got.n_samples == want.n_samples
    torch.testing.assert_close(got.rgb, want.rgb, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.depth, want.depth, rtol=0, atol=1e-5)
    assert bool((got.opacity[~hit] == 0).all())


@torch.no_grad()
def test_fused_rounds_colour_along_the_view_directions():
    """Rays marched in a warped space (NDC) are coloured along their world directions."""
    field = random_field(7, 0, 1.0, 200.0)
    march = random_grid(7, 1, 0.4, 0.0)
    origins, dirs, t_near, t_far = random_rays(7, 1500)
    view_dirs = torch.nn.functional.normalize(torch.randn(1500, 3), dim=1)
    want = reference(field, march, origins, dirs, t_near, t_far, None, view_dirs=view_dirs)
    got = render_rounds_fused(field, march, origins, dirs, t_near, t_far, view_dirs=view_dirs)
    plain = render_rounds_fused(field, march, origins, dirs, t_near, t_far)
    torch.testing.assert_close(got.rgb, want.rgb, rtol=0, atol=1e-5)
    assert float((plain.rgb - got.rgb).abs().max()) > 1e-3  # the directions reach the colour


@torch.no_grad()
def test_fused_rounds_do_not_depend_on_the_thread_count():
    field = random_field(3, 0, 1.0, 200.0)
    march = random_grid(3, 2, 0.4, 1 / 256)
    origins, dirs, t_near, t_far = random_rays(3, 3000)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = render_rounds_fused(field, march, origins, dirs, t_near, t_far)
        torch.set_num_threads(2)
        two = render_rounds_fused(field, march, origins, dirs, t_near, t_far)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one.rgb, two.rgb) and torch.equal(one.depth, two.depth)


def test_fields_the_native_renderer_does_not_cover_go_to_the_reference():
    assert not renders_fused(NgpField(n_levels=4, log2_T=10, n_max=32, contracted=True))
    assert not renders_fused(NgpField(n_levels=4, log2_T=10, n_max=32, table_precision="fp16"))
    assert not renders_fused(NgpField(encoding="frequency"))
    assert not renders_fused(NgpField(n_levels=4, log2_T=10, n_max=32, appearance_dim=65))
    field = NgpField(n_levels=4, log2_T=10, n_max=32)
    field.set_precision("bf16")
    assert not renders_fused(field)
    march = random_grid(0, 1, 0.4, 0.0)
    origins, dirs, t_near, t_far = random_rays(0, 10)
    with pytest.raises(ValueError, match="render_rounds"):
        render_rounds_fused(field, march, origins, dirs, t_near, t_far)


def test_bad_arguments_get_clear_errors():
    field = random_field(0, 2, 1.0, 1.0)
    march = random_grid(0, 1, 0.4, 0.0)
    origins, dirs, t_near, t_far = random_rays(0, 10)
    with pytest.raises(ValueError, match="appearance"):
        render_rounds_fused(field, march, origins, dirs, t_near, t_far)
    w0 = field.color_mlp.weights[0]
    hashed = HashField(1.0, field.encoding.table, field.encoding.meta, list(field.density_mlp.weights), "none",
                       [w0[:, :16], *field.color_mlp.weights[1:]], "sigmoid", w0[:, 16:], torch.zeros(2))
    options = {"samples_per_round": 100, "max_steps_per_round": 4, "max_samples_per_ray": 64,
               "transmittance_threshold": 1e-4, "alpha_threshold": 0.0}
    with pytest.raises(NgpError, match="origins, dirs"):
        render_grid_rounds(origins, dirs[:5], t_near, t_far, march, hashed, **options)
    with pytest.raises(RuntimeError, match="direction_w"):
        render_grid_rounds(origins, dirs, t_near, t_far, march, replace(hashed, appearance=torch.zeros(3)), **options)
    with pytest.raises(NgpError, match="box"):
        render_grid_rounds(origins, dirs, t_near, t_far, march, hashed, box=torch.zeros(3), **options)
    with pytest.raises(RuntimeError, match="round sizes"):
        render_grid_rounds(origins, dirs, t_near, t_far, march, hashed, **{**options, "max_steps_per_round": 0})
