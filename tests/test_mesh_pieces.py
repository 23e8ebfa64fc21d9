"""Connected pieces of a mesh (ngpkit.meshes.pieces) against trimesh's split, and floater removal."""

from __future__ import annotations

import numpy as np
import trimesh

from ngpkit.meshes.pieces import face_pieces, keep_large_pieces


def scattered_spheres(seed: int) -> tuple[trimesh.Trimesh, list[int]]:
    """Disjoint icospheres of random subdivisions at random far-apart places, concatenated with
    their faces shuffled; returns the mesh and each sphere's face count."""
    rng = np.random.default_rng(seed)
    spheres = [trimesh.creation.icosphere(int(rng.integers(0, 4)), radius=float(rng.uniform(0.2, 1.0)))
               for _ in range(int(rng.integers(3, 8)))]
    for i, s in enumerate(spheres):
        s.apply_translation([5.0 * i, float(rng.uniform(-1, 1)), 0.0])
    mesh = trimesh.util.concatenate(spheres)
    order = rng.permutation(len(mesh.faces))
    return trimesh.Trimesh(mesh.vertices, mesh.faces[order], process=False), [len(s.faces) for s in spheres]


def test_pieces_match_trimesh_split_on_disjoint_spheres():
    for seed in range(4):
        mesh, sizes = scattered_spheres(seed)
        count, label = face_pieces(mesh.faces, len(mesh.vertices))
        split = mesh.split(only_watertight=False)
        assert count == len(split) == len(sizes)
        assert sorted(np.bincount(label).tolist()) == sorted(len(p.faces) for p in split) == sorted(sizes)
        for piece in range(count):  # one piece's faces are one sphere's: their vertices lie within 1.1 of a centre
            centre = mesh.vertices[mesh.faces[label == piece]].reshape(-1, 3).mean(axis=0)
            assert np.linalg.norm(mesh.vertices[mesh.faces[label == piece]] - centre, axis=-1).max() < 1.1


def test_keep_large_pieces_drops_the_small_ones_and_their_vertices():
    mesh, sizes = scattered_spheres(7)
    unused = np.vstack([mesh.vertices, [[99.0, 99.0, 99.0]]])  # a vertex no face uses goes too
    vertices, faces, dropped = keep_large_pieces(unused, mesh.faces, 0.5)
    large = [s for s in sizes if s >= 0.5 * max(sizes)]
    assert dropped == len(sizes) - len(large) and len(faces) == sum(large)
    assert faces.min() == 0 and faces.max() == len(vertices) - 1 and len(np.unique(faces)) == len(vertices)
    kept = trimesh.Trimesh(vertices, faces, process=False)
    assert sorted(len(p.faces) for p in kept.split(only_watertight=False)) == sorted(large)
    assert np.isclose(kept.area, sum(p.area for p in mesh.split(only_watertight=False) if len(p.faces) in large))


def test_keep_large_pieces_keeps_everything_at_zero_and_handles_an_empty_mesh():
    mesh, sizes = scattered_spheres(3)
    vertices, faces, dropped = keep_large_pieces(mesh.vertices, mesh.faces, 0.0)
    assert dropped == 0 and len(faces) == sum(sizes)
    np.testing.assert_array_equal(vertices[faces], mesh.vertices[mesh.faces])
    empty = keep_large_pieces(np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0.5)
    assert empty[2] == 0 and len(empty[1]) == 0


def test_faces_touching_at_one_vertex_are_one_piece():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0.0]])
    count, label = face_pieces(np.array([[0, 1, 2], [0, 3, 4]]), len(vertices))
    assert count == 1 and label.tolist() == [0, 0]
