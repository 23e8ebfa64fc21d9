"""Ground-truth mesh signed distance: kernel vs brute-force reference, closed forms, holes, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from ngpkit.errors import DatasetError
from ngpkit.meshes.sdf import MeshNormalization, MeshSDF, load_mesh
from ngpkit.ops import set_backend
from ngpkit.ops.mesh_sdf import (
    prepare_mesh,
    signed_distance,
    signed_distance_torch,
    winding_number,
    winding_number_torch,
)


@pytest.fixture(autouse=True)
def _backend():
    yield
    set_backend("auto")


def sphere_mesh(subdivisions: int = 3, radius: float = 0.5):
    return trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)


def holed_sphere(radius: float = 0.5, subdivisions: int = 2):
    """An icosphere with the faces whose centroid is near the north pole removed (a small hole)."""
    mesh = sphere_mesh(subdivisions, radius)
    keep = mesh.triangles_center[:, 2] < 0.93 * radius
    return trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)


def box_sdf(p: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Closed-form signed distance of an axis-aligned box centred at the origin."""
    q = p.abs() - half
    outside = q.clamp_min(0).norm(dim=-1)
    inside = q.max(dim=-1).values.clamp_max(0)
    return outside + inside


def random_points(n: int, lo: float, hi: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * (hi - lo) + lo


@pytest.mark.parametrize("sign", ["unsigned", "pseudonormal", "winding", "auto"])
@pytest.mark.parametrize("shape", ["sphere", "holed", "box"])
def test_native_matches_reference(sign, shape):
    mesh = {"sphere": sphere_mesh(1), "holed": holed_sphere(), "box": trimesh.creation.box((0.6, 0.4, 0.8))}[shape]
    prepared = prepare_mesh(torch.tensor(mesh.vertices), torch.tensor(mesh.faces))
    seed = int(torch.randint(0, 2**31 - 1, ()).item())  # fresh inputs every run
    pts = random_points(400, -0.8, 0.8, seed)
    ref, _ = signed_distance_torch(pts, prepared, sign)
    set_backend("native")
    nat, face = signed_distance(pts, prepared, sign)
    assert torch.allclose(nat.abs(), ref.abs(), atol=2e-6), f"seed {seed}"
    # The sign may only differ where the two winding-number evaluations (fast vs exact) sit on
    # either side of 1/2, i.e. essentially on the surface.
    differ = torch.sign(nat) != torch.sign(ref)
    assert bool((ref[differ].abs() < 1e-3).all()), f"seed {seed}"
    # The returned face is a closest one: the distance to that triangle is the minimum.
    from ngpkit.ops.mesh_sdf import _closest_torch

    d2, _, _ = _closest_torch(pts.to(torch.float64), prepared.tri[face].to(torch.float64))
    assert torch.allclose(d2.diagonal().sqrt().float(), ref.abs(), atol=2e-6), f"seed {seed}"


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_icosphere_matches_sphere_within_mesh_tolerance(backend):
    set_backend(backend)
    r = 0.5
    mesh = sphere_mesh(2, r)
    # The polyhedron lies between its face planes' smallest distance and the vertex radius.
    normals = mesh.face_normals
    r_in = float(np.min(np.abs(np.einsum("ij,ij->i", normals, mesh.triangles_center))))
    gt = MeshSDF(mesh.vertices, mesh.faces)
    assert gt.closed
    pts = random_points(300, -0.9, 0.9, 1)
    d = gt(pts)
    analytic = pts.norm(dim=-1) - r
    assert float((d - analytic).abs().max()) <= (r - r_in) + 1e-5
    assert float((d - analytic).abs().max()) > 0  # the polyhedron is not the sphere
    far = (pts.norm(dim=-1) - r).abs() > (r - r_in) + 1e-4
    assert torch.equal(d[far] < 0, analytic[far] < 0)


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_box_closed_form(backend):
    set_backend(backend)
    extents = (0.6, 0.4, 0.8)
    mesh = trimesh.creation.box(extents)
    gt = MeshSDF(mesh.vertices, mesh.faces)
    pts = random_points(500, -0.7, 0.7, 2)
    expected = box_sdf(pts, torch.tensor(extents) / 2)
    assert torch.allclose(gt(pts), expected, atol=1e-5)
    # Exactly on a face: zero.
    on_face = torch.tensor([[0.3, 0.0, 0.1], [0.0, -0.2, 0.05]])
    assert torch.allclose(gt(on_face), torch.zeros(2), atol=1e-6)


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_sign_with_a_hole_is_right_away_from_the_hole(backend):
    set_backend(backend)
    r = 0.5
    mesh = holed_sphere(r)
    gt = MeshSDF(mesh.vertices, mesh.faces)
    assert not gt.closed
    pts = random_points(800, -0.8, 0.8, 3)
    hole_centre = torch.tensor([0.0, 0.0, r])
    away = ((pts - hole_centre).norm(dim=-1) > 0.35) & ((pts.norm(dim=-1) - r).abs() > 0.01)
    inside = pts.norm(dim=-1) < r
    d = gt(pts)
    assert int(away.sum()) > 500
    assert torch.equal(d[away] < 0, inside[away])
    # Near the hole, wherever the winding number clearly decides, "auto" agrees with it.
    near = random_points(3000, -0.2, 0.2, 5) + hole_centre
    w = winding_number_torch(near, gt.prepared)
    clear = (w - 0.5).abs() > 0.2
    assert int(clear.sum()) > 1000
    assert torch.equal((gt(near) < 0)[clear], (w > 0.5)[clear])


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_winding_sign_handles_self_intersection(backend):
    """Two overlapping spheres in one mesh (no boolean union): inside A but outside B, the closest
    surface is B's, whose pseudonormal says 'outside'; the winding number (2 in the overlap, 1 in
    either ball) is right. This is why --sign winding exists."""
    set_backend(backend)
    a = sphere_mesh(2, 0.4).apply_translation((-0.2, 0, 0))
    b = sphere_mesh(2, 0.4).apply_translation((0.2, 0, 0))
    both = trimesh.util.concatenate([a, b])
    prepared = prepare_mesh(torch.tensor(both.vertices), torch.tensor(both.faces))
    pts = torch.tensor([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.0]])
    inside_union = torch.tensor([True, True, True, True])
    assert torch.equal(signed_distance(pts, prepared, "winding")[0] < 0, inside_union)
    assert not torch.equal(signed_distance(pts, prepared, "pseudonormal")[0] < 0, inside_union)


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_winding_number(backend):
    set_backend(backend)
    mesh = sphere_mesh(2)
    prepared = prepare_mesh(torch.tensor(mesh.vertices), torch.tensor(mesh.faces))
    pts = random_points(500, -0.8, 0.8, 4)
    w = winding_number(pts, prepared)
    exact = winding_number_torch(pts, prepared)
    assert float((w - exact).abs().max()) < 0.05
    radius = pts.norm(dim=-1)
    assert bool((exact[radius < 0.4] - 1).abs().max() < 1e-4)
    assert bool(exact[radius > 0.6].abs().max() < 1e-4)


def test_open_edge_flags():
    mesh = sphere_mesh(1)
    assert prepare_mesh(torch.tensor(mesh.vertices), torch.tensor(mesh.faces)).closed
    faces = mesh.faces.copy()
    faces[0] = faces[0][::-1]  # one flipped face: inconsistent orientation on its three edges
    flipped = prepare_mesh(torch.tensor(mesh.vertices), torch.tensor(faces))
    assert not flipped.closed
    assert bool(flipped.open[0, 3:].all())
    holed = holed_sphere()
    prepared = prepare_mesh(torch.tensor(holed.vertices), torch.tensor(holed.faces))
    n_boundary_edges = int(prepared.open[:, 3:].sum())
    edges = trimesh.grouping.group_rows(np.sort(holed.edges, axis=1), require_count=1)
    assert n_boundary_edges == len(edges)


def test_normalization_round_trip_and_bounds():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3)) * np.array([3.0, 1.0, 0.5]) + 7.0
    norm = MeshNormalization.fit(v, margin=0.05)
    u = norm.to_unit(v)
    assert np.allclose(norm.from_unit(u), v)
    assert u.min() >= 0.05 - 1e-9 and u.max() <= 0.95 + 1e-9
    assert math.isclose(float(np.ptp(u, axis=0).max()), 0.9, rel_tol=1e-9)
    assert np.allclose((u.min(0) + u.max(0)) / 2, 0.5)


def test_surface_samples_lie_on_the_surface_and_follow_area():
    extents = (1.0, 0.5, 0.25)
    mesh = trimesh.creation.box(extents)
    gt = MeshSDF(mesh.vertices, mesh.faces)
    pts = gt.sample_surface(20000, torch.Generator().manual_seed(0))
    assert float(gt(pts).abs().max()) < 1e-5
    # Faces perpendicular to x have area 0.5*0.25 each, of a total of 2*(0.5 + 0.25 + 0.125).
    on_x = (pts[:, 0].abs() - 0.5).abs() < 1e-5
    expected = 2 * 0.125 / (2 * (0.5 + 0.25 + 0.125))
    assert abs(float(on_x.float().mean()) - expected) < 0.015


def test_load_mesh_errors(tmp_path):
    empty = tmp_path / "empty.obj"
    empty.write_text("# no geometry\n")
    with pytest.raises(DatasetError, match="empty.obj"):
        load_mesh(empty)
    points_only = tmp_path / "points.obj"
    points_only.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(DatasetError, match="points.obj"):
        load_mesh(points_only)
    garbage = tmp_path / "broken.ply"
    garbage.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x01")
    with pytest.raises(DatasetError, match="broken.ply"):
        load_mesh(garbage)
    with pytest.raises(DatasetError, match="missing.obj"):
        load_mesh(tmp_path / "missing.obj")
    other = tmp_path / "mesh.xyz"
    other.write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="mesh.xyz"):
        load_mesh(other)
    degenerate = tmp_path / "flat.obj"
    degenerate.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(DatasetError, match="flat.obj"):
        load_mesh(degenerate)


def test_from_file_normalises(tmp_path):
    path = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=3.0).apply_translation((10, 0, 0)).export(path)
    gt, norm = MeshSDF.from_file(path, margin=0.05)
    assert gt.closed
    centre = torch.tensor([[0.5, 0.5, 0.5]])
    assert float(gt(centre)[0]) == pytest.approx(-0.45, abs=0.01)
    assert np.allclose(norm.center, (10, 0, 0), atol=1e-6)
