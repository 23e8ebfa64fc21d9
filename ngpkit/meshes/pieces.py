"""A triangle mesh's connected pieces, and dropping the small ones (floaters in a radiance field's
marching-cubes surface).

Pieces are found on the vertex graph with scipy's sparse connected components: on a 3.1 M-face
fox surface this takes 0.5 s and 0.1 GB, where trimesh's `split` (face adjacency, one Trimesh per
piece) took 14 s and 1.5 GB. Two faces are in one piece when a chain of shared vertices joins
them, so faces that touch only at a vertex count as one piece (trimesh asks for a shared edge).
"""

from __future__ import annotations

import numpy as np


def face_pieces(faces: np.ndarray, vertex_count: int) -> tuple[int, np.ndarray]:
    """(the number of pieces, each face's piece label (F,)) of a mesh with faces (F, 3) into
    `vertex_count` vertices; vertices no face uses are pieces of their own and get no label."""
    import scipy.sparse as sparse
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, np.int64)
    if len(faces) == 0:
        return 0, np.zeros(0, np.int64)
    edges = sparse.coo_matrix((np.ones(2 * len(faces), np.int8),
                               (faces[:, :2].T.reshape(-1), faces[:, 1:].T.reshape(-1))),
                              shape=(vertex_count, vertex_count))
    _, vertex_label = connected_components(edges, directed=False)
    used, face_label = np.unique(vertex_label[faces[:, 0]], return_inverse=True)
    return len(used), face_label.reshape(-1)


def keep_large_pieces(vertices: np.ndarray, faces: np.ndarray,
                      min_fraction: float) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices, faces, pieces dropped): the mesh without the pieces that have fewer faces than
    `min_fraction` of the largest piece's, and without the vertices left unused."""
    count, label = face_pieces(faces, len(vertices))
    if count == 0:
        return vertices, faces, 0
    sizes = np.bincount(label, minlength=count)
    large = sizes >= min_fraction * sizes.max()
    kept = np.asarray(faces)[large[label]]
    used, remapped = np.unique(kept.reshape(-1), return_inverse=True)
    return np.asarray(vertices)[used], remapped.reshape(-1, 3).astype(np.int64), int(count - large.sum())
