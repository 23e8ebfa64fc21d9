"""Signed distance from points to a triangle mesh: a brute-force PyTorch reference and a BVH kernel.

Distance: the exact Euclidean distance to the closest triangle. Sign (negative inside), chosen by
`sign`:
- "pseudonormal": the angle-weighted pseudonormal of the closest feature (Bærentzen & Aanæs 2005);
  exact for closed, consistently oriented meshes and as cheap as the distance itself;
- "winding": generalised winding number > 1/2 (Jacobson et al. 2013); robust to holes, gaps and
  self-intersections; the kernel uses the first-order dipole far field of Barill et al. 2018;
- "auto" (default): pseudonormal, except where the closest feature touches an open (boundary,
  non-manifold or inconsistently oriented) edge, where the pseudonormal is meaningless and the
  winding number decides; on a closed mesh this is the pseudonormal everywhere. Meshes that are
  closed but self-intersecting (overlapping parts never merged) need "winding";
- "unsigned": |d| only.

Why a hand-written kernel: on the 2-core target (bunny, 4,968 faces, 10^6 points uniform in its
bounding box) libigl's `signed_distance` ran at 0.29M (pseudonormal) / 0.21M (fast winding
number) queries/s and point-cloud-utils at 0.14M; training an SDF needs fresh ground truth every
step. This BVH (binned SAH, leaves of 4, nearest child first, plane-distance rejection) computes
the same exact distance at 1.0M/s uniform in the (larger) normalised cube and 3.2M/s near the
surface with the "auto" sign (ngpkit.bench.mesh_sdf).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from ngpkit.ops.backend import use_native

SIGN_MODES = {"unsigned": 0, "pseudonormal": 1, "winding": 2, "auto": 3}
EXTENSION = "mesh_sdf"


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)


@dataclass
class PreparedMesh:
    """Triangles and the per-feature data both implementations share (float32 unless noted).

    tri (F, 3, 3); normals (F, 7, 3) pseudonormals of face, vertices 0..2, edges 01 12 20;
    open (F, 6) bool: vertex 0..2 / edge 01 12 20 touches an open edge; closed: no open edge at all.
    """

    tri: torch.Tensor
    normals: torch.Tensor
    open: torch.Tensor
    closed: bool
    _bvh: tuple | None = None  # native BVH, built on first native query


def prepare_mesh(vertices: torch.Tensor, faces: torch.Tensor) -> PreparedMesh:
    """Pseudonormals and open-edge flags of a mesh; faces of zero area must be removed beforehand."""
    v = vertices.detach().to(torch.float64)
    f = faces.to(torch.int64)
    tri = v[f]  # (F, 3, 3)
    face_n = _unit(torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1))

    # Vertex pseudonormals: incident face normals weighted by the incident angle.
    vert_n = torch.zeros_like(v)
    for k in range(3):
        e1 = _unit(tri[:, (k + 1) % 3] - tri[:, k])
        e2 = _unit(tri[:, (k + 2) % 3] - tri[:, k])
        angle = torch.arccos((e1 * e2).sum(-1).clamp(-1.0, 1.0))
        vert_n.index_add_(0, f[:, k], face_n * angle[:, None])
    vert_n = _unit(vert_n)

    # Edge pseudonormals: sum of the normals of the faces sharing the (undirected) edge.
    a = torch.cat([f[:, 0], f[:, 1], f[:, 2]])  # edges 01, 12, 20 of every face, face-major per k
    b = torch.cat([f[:, 1], f[:, 2], f[:, 0]])
    key = torch.minimum(a, b) * (v.shape[0] + 1) + torch.maximum(a, b)
    _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    n_edges = counts.numel()
    edge_n = torch.zeros(n_edges, 3, dtype=torch.float64).index_add_(0, inverse, face_n.repeat(3, 1))
    # Orientation: a manifold edge is used once in each direction.
    forward = torch.zeros(n_edges, dtype=torch.int64).index_add_(0, inverse, (a < b).to(torch.int64))
    edge_open = (counts != 2) | (forward != 1)
    vert_open = torch.zeros(v.shape[0], dtype=torch.bool)
    vert_open[a[edge_open[inverse]]] = True
    vert_open[b[edge_open[inverse]]] = True

    n_faces = f.shape[0]
    per_edge = inverse.view(3, n_faces).t()  # (F, 3) edge ids of 01, 12, 20
    normals = torch.stack(
        [face_n, vert_n[f[:, 0]], vert_n[f[:, 1]], vert_n[f[:, 2]]] + [_unit(edge_n[per_edge[:, k]]) for k in range(3)],
        dim=1,
    )
    open_flags = torch.cat([vert_open[f], edge_open[per_edge]], dim=1)
    return PreparedMesh(
        tri=tri.to(torch.float32).contiguous(),
        normals=normals.to(torch.float32).contiguous(),
        open=open_flags,
        closed=not bool(edge_open.any()),
    )


# --- PyTorch reference ----------------------------------------------------------------------


def _solid_angles(p: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """(P, F) signed solid angles of every triangle seen from every point (Van Oosterom & Strackee)."""
    x = tri[None, :, 0] - p[:, None]
    y = tri[None, :, 1] - p[:, None]
    z = tri[None, :, 2] - p[:, None]
    lx, ly, lz = x.norm(dim=-1), y.norm(dim=-1), z.norm(dim=-1)
    num = (x * torch.cross(y, z, dim=-1)).sum(-1)
    den = lx * ly * lz + (x * y).sum(-1) * lz + (x * z).sum(-1) * ly + (y * z).sum(-1) * lx
    return 2.0 * torch.atan2(num, den)


def winding_number_torch(points: torch.Tensor, mesh: PreparedMesh, chunk: int = 2048) -> torch.Tensor:
    """Exact generalised winding number (sum of solid angles / 4π), float64 accumulation."""
    tri = mesh.tri.to(torch.float64)
    out = [(_solid_angles(p.to(torch.float64), tri).sum(1) / (4 * math.pi)) for p in points.split(chunk)]
    return torch.cat(out).to(torch.float32) if out else points.new_zeros(0)


def _closest_torch(p: torch.Tensor, tri: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Squared distance, closest point and feature region (0 face, 1..3 vertex, 4..6 edge) per (P, F).

    Formulated differently from the kernel on purpose: projection onto the plane when it falls
    inside the triangle, else the nearest of the three clamped segment projections.
    """
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    q = p[:, None]
    n = torch.cross(b - a, c - a, dim=-1)
    n2 = (n * n).sum(-1, keepdim=True)
    proj = q - ((q - a) * n).sum(-1, keepdim=True) / n2 * n
    inside = torch.ones(proj.shape[:2], dtype=torch.bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= (torch.cross(w - u, proj - u, dim=-1) * n).sum(-1) >= 0
    best_d2 = torch.full(proj.shape[:2], math.inf, dtype=p.dtype)
    best_c = proj.clone()
    region = torch.zeros(proj.shape[:2], dtype=torch.int64)
    for k, (u, w) in enumerate(((a, b), (b, c), (c, a))):
        e = w - u
        t = (((q - u) * e).sum(-1) / (e * e).sum(-1)).clamp(0.0, 1.0)
        pt = u + t[..., None] * e
        d2 = ((q - pt) ** 2).sum(-1)
        better = d2 < best_d2
        reg = torch.full_like(region, 4 + k)
        reg = torch.where(t <= 0.0, torch.full_like(region, 1 + k), reg)
        reg = torch.where(t >= 1.0, torch.full_like(region, 1 + (k + 1) % 3), reg)
        best_d2 = torch.where(better, d2, best_d2)
        best_c = torch.where(better[..., None], pt, best_c)
        region = torch.where(better, reg, region)
    face_d2 = ((q - proj) ** 2).sum(-1)
    best_d2 = torch.where(inside, face_d2, best_d2)
    best_c = torch.where(inside[..., None], proj, best_c)
    region = torch.where(inside, torch.zeros_like(region), region)
    return best_d2, best_c, region


def signed_distance_torch(
    points: torch.Tensor, mesh: PreparedMesh, sign: str = "auto", chunk: int = 1024
) -> tuple[torch.Tensor, torch.Tensor]:
    """Brute-force reference: (sdf (N,), closest face (N,)); O(N·F), for tests and small meshes."""
    mode = SIGN_MODES[sign]
    tri = mesh.tri.to(torch.float64)
    sdf_parts, face_parts = [], []
    for p in points.to(torch.float64).split(chunk):
        d2, c, region = _closest_torch(p, tri)
        d2min, face = d2.min(dim=1)
        rows = torch.arange(p.shape[0])
        reg = region[rows, face]
        closest = c[rows, face]
        dist = d2min.clamp_min(0).sqrt()
        if mode == 0:
            sdf = dist
        else:
            normal = mesh.normals.to(torch.float64)[face, reg]
            inside = ((p - closest) * normal).sum(-1) < 0
            if mode >= 2:
                need = torch.ones_like(inside) if mode == 2 else (reg > 0) & mesh.open[face, (reg - 1).clamp_min(0)]
                if bool(need.any()):
                    wn = (_solid_angles(p[need], tri).sum(1) / (4 * math.pi)) > 0.5
                    inside = inside.clone()
                    inside[need] = wn
            sdf = torch.where(inside, -dist, dist)
        sdf_parts.append(sdf)
        face_parts.append(face)
    if not sdf_parts:
        return points.new_zeros(0), torch.zeros(0, dtype=torch.int64)
    return torch.cat(sdf_parts).to(torch.float32), torch.cat(face_parts)


# --- native dispatch ------------------------------------------------------------------------


def _native_bvh(mesh: PreparedMesh, ext) -> tuple:
    if mesh._bvh is None:
        perm, nodes_f, nodes_i, dipole = ext.bvh_build(mesh.tri.reshape(-1, 9), 4)
        mesh._bvh = (
            perm,
            torch.cat([mesh.tri.reshape(-1, 9), mesh.normals[:, 0]], dim=1)[perm].contiguous(),
            nodes_f,
            nodes_i,
            dipole,
            mesh.normals.reshape(-1, 21)[perm].contiguous(),
            mesh.open[perm].to(torch.uint8).contiguous(),
        )
    return mesh._bvh


_warned_slow = False


def signed_distance(
    points: torch.Tensor, mesh: PreparedMesh, sign: str = "auto", beta: float = 2.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance of `points` (N, 3) to `mesh`: (sdf (N,) float32, closest face index (N,)).

    `beta` is the far-field accuracy of the kernel's winding number (a node of radius r is
    approximated from distances > beta·r); the reference evaluates it exactly.
    """
    global _warned_slow
    if sign not in SIGN_MODES:
        raise ValueError(f"sign must be one of {sorted(SIGN_MODES)}, got {sign!r}")
    pts = points.detach().to(torch.float32).contiguous()
    if use_native(EXTENSION, pts):
        from ngpkit.ops.native import load

        ext = load(EXTENSION)
        perm, tri, nodes_f, nodes_i, dipole, normals, open_ = _native_bvh(mesh, ext)
        sdf, face = ext.mesh_sdf_query(pts.cpu(), tri, nodes_f, nodes_i, dipole, normals, open_, SIGN_MODES[sign], beta)
        return sdf.to(points.device), perm[face].to(points.device)
    if not _warned_slow and pts.shape[0] * mesh.tri.shape[0] > 1e9:
        warnings.warn("ngpkit: mesh signed distance on the brute-force reference path (slow)", RuntimeWarning, stacklevel=2)
        _warned_slow = True
    sdf, face = signed_distance_torch(pts.cpu(), mesh, sign)
    return sdf.to(points.device), face.to(points.device)


def winding_number(points: torch.Tensor, mesh: PreparedMesh, beta: float = 2.0) -> torch.Tensor:
    """Generalised winding number of `points` (N, 3): ≈ 1 inside a closed mesh, 0 outside."""
    pts = points.detach().to(torch.float32).contiguous()
    if use_native(EXTENSION, pts):
        from ngpkit.ops.native import load

        ext = load(EXTENSION)
        _, tri, _, nodes_i, dipole, _, _ = _native_bvh(mesh, ext)
        return ext.mesh_winding_number(pts.cpu(), tri, nodes_i, dipole, beta).to(points.device)
    return winding_number_torch(pts.cpu(), mesh).to(points.device)
