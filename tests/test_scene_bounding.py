"""How Instant-NGP bounds each scene kind: a subject in real surroundings gets an inner cube at
the subject (cameras outside it, as in instant-ngp's frame) and cascades out to the far bounds;
a stated extent wins; forward-facing scenes are bounded by their frusta (or NDC) in one cascade."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ngpkit.cameras.paths import pinhole_cameras
from ngpkit.cameras.poses import look_at
from ngpkit.data.normalize import apply_normalization, surround_extent, unit_cube_normalization
from ngpkit.data.scene import Scene
from ngpkit.fields.ngp import NgpField
from ngpkit.render.shading import color_by_ray, color_per_ray
from ngpkit.tasks.ngp import n_cascades_for


def surround_scene(center=(1.0, -2.0, 0.5), radius: float = 4.0, far: float = 10.0, n: int = 12,
                   kind: str = "unbounded", extent_scale: float | None = None) -> Scene:
    center = np.asarray(center)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = center + radius * np.stack([np.cos(angles), np.sin(angles), 0.3 * np.ones(n)], axis=1) / np.sqrt(1.09)
    c2w = np.stack([look_at(eye, center, up=np.array([0.0, 0.0, 1.0])) for eye in eyes])
    cameras = pinhole_cameras(c2w, 8, 8, 8.0, 8.0)
    return Scene(format="test", root=Path("s"), names=[f"v{i}" for i in range(n)], images=[], cameras=cameras,
                 splits={"train": np.arange(n)}, aabb=np.stack([center - 0.5, center + 0.5]).astype(np.float32),
                 near=np.full(n, 0.1), far=np.full(n, far), kind=kind, extent_scale=extent_scale)


def normalized(scene: Scene) -> Scene:
    return apply_normalization(scene, unit_cube_normalization(scene))


def test_the_subject_is_the_inner_cube_and_the_cameras_lie_outside_it():
    scene = normalized(surround_scene())
    eyes = scene.cameras.c2w[:, :3, 3].double().numpy()
    distance = np.linalg.norm(eyes - 0.5, axis=1)
    np.testing.assert_allclose(distance, 4.0 / 3.0, rtol=1e-5)  # instant-ngp's cameras at 1.33 of a 0.5 cube
    np.testing.assert_allclose(scene.center(), [0.5, 0.5, 0.5], atol=1e-5)


@pytest.mark.parametrize(("far", "cascades"), [(4.5, 3), (10.0, 3), (14.0, 4), (40.0, 5), (1e4, 5)])
def test_cascades_reach_the_far_bounds_up_to_sixteen(far, cascades):
    # far points: the camera (at 4/3) plus far / 3 along its axis through the centre
    scene = normalized(surround_scene(far=far))
    reach = max(4.0 / 3.0, far / 3.0 - 4.0 / 3.0) / 0.5
    assert surround_extent(scene, np.array([[0.0] * 3, [1.0] * 3])) == min(16.0, 2.0 ** np.ceil(np.log2(reach)))
    assert n_cascades_for(scene) == cascades


def test_a_stated_extent_wins_and_object_scenes_keep_theirs():
    stated = surround_scene(extent_scale=2.0)
    assert n_cascades_for(normalized(stated)) == 2
    np.testing.assert_allclose(unit_cube_normalization(stated).scale, 1.0)  # its aabb (side 1) is the unit cube
    assert n_cascades_for(normalized(surround_scene(kind="object", extent_scale=1.0))) == 1


def test_forward_facing_scenes_have_one_cascade():
    scene = surround_scene(kind="forward-facing")
    assert n_cascades_for(scene) == 1 and n_cascades_for(scene, ndc=True) == 1


def test_ndc_and_compaction_follow_the_kind_unless_set():
    from ngpkit.errors import NgpError
    from ngpkit.tasks.ngp import NgpConfig, NgpTask, uses_ndc
    from ngpkit.tasks.ngp_grid import GridSamplerConfig

    forward = surround_scene(kind="forward-facing")
    assert uses_ndc(forward, True) and not uses_ndc(forward)
    with pytest.raises(NgpError, match="forward-facing scenes only"):
        uses_ndc(surround_scene(), True)
    config = NgpConfig()
    task = NgpTask(normalized(surround_scene(kind="object", extent_scale=1.0)), config, torch.device("cpu"))
    assert task.sampling.name == "grid" and task.sampling.compact and task.sampling.cone_angle == 0.0
    assert not task.ndc and task.distortion == 0.0
    task = NgpTask(normalized(surround_scene()), config, torch.device("cpu"))
    assert not task.ndc and task.distortion > 0
    assert task.sampling.name == "proposal" and task.sampling.spacing == "piecewise"  # real captures: proposals
    assert task.field.domain_scale == 2 ** (task.n_cascades - 1) > 1
    grid = NgpTask(normalized(surround_scene()), NgpConfig(sampler=GridSamplerConfig()), torch.device("cpu"))
    assert not grid.sampling.compact and grid.sampling.cone_angle > 0  # the grid in real surroundings: growing steps
    task = NgpTask(normalized(forward), config, torch.device("cpu"))  # bounded by the training frusta
    assert not task.ndc and task.n_cascades == 1 and task.sampling.name == "proposal"
    assert task.field.domain_scale == 1 and task.sampling.spacing == "disparity"
    config.rays.ndc = True
    task = NgpTask(normalized(forward), dataclasses.replace(config, sampler=GridSamplerConfig(compact=True)),
                   torch.device("cpu"))
    assert task.ndc and task.sampling.compact and task.n_cascades == 1 and task.sampling.cone_angle == 0.0
    task = NgpTask(normalized(forward), config, torch.device("cpu"))
    assert task.ndc and task.sampling.name == "proposal" and task.sampling.spacing == "linear"  # NDC: linear in disparity


def test_rays_of_cameras_inside_the_grid_start_at_their_near_bound():
    """In a capture around a subject the cameras lie inside the outer cascades: marching starts at
    each view's near bound, not at the camera (where floaters would grow), and never before the box."""
    from ngpkit.tasks.ngp import NgpConfig, NgpTask
    from ngpkit.tasks.ngp_grid import GridSamplerConfig

    scene = normalized(surround_scene(far=40.0))
    task = NgpTask(scene, NgpConfig(sampler=GridSamplerConfig()), torch.device("cpu"))  # the grid marches
    eyes = scene.cameras.c2w[:, :3, 3].float()
    dirs = torch.nn.functional.normalize(-scene.cameras.c2w[:, :3, 2].float(), dim=1)
    near = torch.as_tensor(scene.near, dtype=torch.float32) * 3.0
    _, _, free, _, _ = task.rays.march(eyes, dirs)
    assert bool((free == 0).all())  # inside the grid: the box alone would start at the camera
    _, _, t_near, t_far, _ = task.rays.march(eyes, dirs, near)
    torch.testing.assert_close(t_near, near)
    assert bool((t_far > t_near).all())
    samples = task.sampling.march(eyes, dirs, None, t_near=t_near, t_far=t_far).samples
    assert samples.n_samples > 0 and bool((samples.t0 >= near[samples.ray_indices]).all())


def test_the_field_encodes_the_whole_cascaded_box():
    """With cascades the field's encoding spans their whole box (instant-ngp's aabb), not the unit
    cube: a grid encoding clamps to [0, 1], so a point beyond the cube would read its face."""
    torch.manual_seed(0)
    field = NgpField(n_levels=4, log2_T=12, n_min=4, n_max=64, domain_scale=4.0)
    with torch.no_grad():
        field.encoding.table.uniform_(-1, 1)
        inside_box = torch.tensor([[1.7, 0.5, 0.5]])  # beyond the unit cube, inside 0.5 +- 2
        on_face = torch.tensor([[1.0, 0.5, 0.5]])
        assert not torch.allclose(field._encode(inside_box), field._encode(on_face))
        assert torch.equal(field._encode(inside_box), field.encoding((inside_box - 0.5) / 4.0 + 0.5))
        unit = NgpField(n_levels=4, log2_T=12, n_min=4, n_max=64)
        unit.encoding.table.copy_(field.encoding.table)
        assert torch.equal(unit._encode(inside_box), unit._encode(on_face))  # the unit cube's field clamps


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_colour_per_ray_is_the_colour_of_each_sample_with_its_rays_direction(precision):
    """`ngpkit.render.shading.color_per_ray` (proposal inference: one direction encoding per ray; in fp32 its share of the
    first layer once per ray, in bf16 one input buffer) gives the colours of `color` with each ray's
    direction and the one appearance vector repeated for its samples."""
    torch.manual_seed(1)
    field = NgpField(n_levels=4, log2_T=12, n_min=4, n_max=64, appearance_dim=5)
    field.color_mlp.precision = precision
    n_rays, k = 6, 4
    dirs = torch.nn.functional.normalize(torch.randn(n_rays, 3), dim=-1)
    code = torch.randn(5)
    with torch.no_grad():
        field.encoding.table.uniform_(-1, 1)
        _, h = field.geometry(torch.rand(n_rays * k, 3))
        expected = field.color(h, dirs.repeat_interleave(k, 0), code.expand(n_rays * k, 5))
        torch.testing.assert_close(color_per_ray(field, h, dirs, k, code), expected, rtol=1e-6, atol=1e-6)
        assert not torch.allclose(color_per_ray(field, h, dirs.flip(0), k, code), expected, atol=1e-4)
        with pytest.raises(ValueError, match="appearance"):
            color_per_ray(field, h, dirs, k, None)
        with pytest.raises(ValueError, match="6 x 3"):
            color_per_ray(field, h, dirs, 3, code)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_colour_by_ray_is_the_colour_of_each_sample_along_its_rays_direction(precision):
    """`ngpkit.render.shading.color_by_ray` (a march's visible samples: samples of any rays in any
    order, one direction encoding per ray) gives the colours of `color` with each sample's ray's
    direction and the one appearance vector."""
    torch.manual_seed(2)
    field = NgpField(n_levels=4, log2_T=12, n_min=4, n_max=64, appearance_dim=5)
    field.color_mlp.precision = precision
    n_rays, n_samples = 7, 40
    dirs = torch.nn.functional.normalize(torch.randn(n_rays, 3), dim=-1)
    ray_of = torch.randint(0, n_rays, (n_samples,))
    code = torch.randn(5)
    with torch.no_grad():
        field.encoding.table.uniform_(-1, 1)
        _, h = field.geometry(torch.rand(n_samples, 3))
        expected = field.color(h, dirs.index_select(0, ray_of), code.expand(n_samples, 5))
        torch.testing.assert_close(color_by_ray(field, h, dirs, ray_of, code), expected, rtol=1e-6, atol=1e-6)
        assert not torch.allclose(color_by_ray(field, h, dirs, (ray_of + 1) % n_rays, code), expected, atol=1e-4)
        with pytest.raises(ValueError, match="appearance"):
            color_by_ray(field, h, dirs, ray_of, None)
        with pytest.raises(ValueError, match="one ray per sample"):
            color_by_ray(field, h, dirs, ray_of[:-1], code)


def test_contraction_keeps_the_subject_cube_and_maps_all_of_space_into_the_encoding():
    """mip-NeRF 360's contraction in the L-infinity norm (eq. 10): the subject's cube [0, 1]^3
    fills the middle half of the encoding unchanged, a point at L-infinity distance r > 1 (in units
    of the cube's half side) lands at 2 - 1/r, infinity on the encoding's faces; continuous at the
    cube and monotone along every ray leaving it."""
    from ngpkit.fields.ngp import contract, domain_resolution, to_domain

    inside = torch.rand(100, 3, dtype=torch.float64)
    torch.testing.assert_close(contract(inside), 0.5 * inside + 0.25)
    direction = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=1)
    unit = direction / direction.abs().amax(dim=1, keepdim=True)  # L-infinity norm 1
    for r in (1.0, 1.5, 4.0, 1e6):
        y = 4.0 * (contract(0.5 + 0.5 * r * unit) - 0.5)  # back to the contracted [-2, 2]^3
        torch.testing.assert_close(y.abs().amax(dim=1), torch.full((50,), 2.0 - 1.0 / r, dtype=torch.float64))
        torch.testing.assert_close(y / y.abs().amax(dim=1, keepdim=True), unit)  # the direction is kept
    far = contract(0.5 + 0.5 * torch.linspace(1.0, 1e4, 200, dtype=torch.float64)[:, None] * unit[:1])
    assert bool((far.diff(dim=0) * unit[:1].sign() >= 0).all()) and bool(((far >= 0) & (far <= 1)).all())
    assert torch.equal(to_domain(inside, 8.0, contracted=True), contract(inside))
    assert domain_resolution(2048, 8.0) == 16384 and domain_resolution(2048, 8.0, contracted=True) == 4096


def test_contraction_is_for_unbounded_scenes_and_reaches_the_field_and_the_proposals():
    from ngpkit.errors import NgpError
    from ngpkit.tasks.ngp import NgpConfig, NgpTask

    config = NgpConfig()
    config.model.contraction = True
    task = NgpTask(normalized(surround_scene()), config, torch.device("cpu"))
    assert task.field.contracted and all(network.contracted for network in task.sampling.proposal.networks)
    assert task.field.encoding.n_max == 2 * config.model.n_max  # the subject's cube keeps n_max cells
    assert [network.encoding.n_max for network in task.sampling.proposal.networks] == \
        [2 * m for m in task.config.sampler.n_max]
    far_point = torch.tensor([[40.0, 0.5, 0.5]])  # beyond the cascaded box: still its own features
    with torch.no_grad():
        task.field.encoding.table.uniform_(-1, 1)
        assert not torch.allclose(task.field._encode(far_point), task.field._encode(torch.tensor([[4.0, 0.5, 0.5]])))
    with pytest.raises(NgpError, match="model.contraction applies to unbounded scenes"):
        NgpTask(normalized(surround_scene(kind="forward-facing")), config, torch.device("cpu"))
