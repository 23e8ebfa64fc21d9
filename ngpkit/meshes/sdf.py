"""Ground-truth signed distance of triangle meshes, in the unit cube the SDF task trains in.

`load_mesh` reads OBJ / PLY / STL / OFF / GLB through trimesh (vertices checked finite as read,
then merged; degenerate faces dropped) with errors that name the file; `MeshNormalization` maps the mesh's bounding box into
[0, 1]^3 (centred, longest side 1 − 2·margin) and back; `MeshSDF` answers exact signed-distance
queries (negative inside) and draws area-uniform surface samples.

The distance kernel (ngpkit.ops.mesh_sdf) is a BVH closest-point search with the sign from the
closest feature's angle-weighted pseudonormal, switching to the generalised winding number
where that feature touches an open edge; so closed meshes are signed exactly and meshes with
holes stay right away from the holes. Why this choice: on the 2-core x86 target (Stanford bunny,
4,968 faces with open edges, normalised as here, 10^6 points, median of 5, benchmark lock held;
`python -m ngpkit.bench.mesh_sdf MESH`) it answers 1.0M queries/s uniform in the cube,
3.2M/s near the surface and 2.7M/s on the SDF task's training mix (the winding number for every
point: 0.55-0.6M/s), while libigl's signed_distance ran at 0.29M/s (pseudonormal) and 0.21M/s
(fast winding number) and point-cloud-utils at 0.14M/s on points uniform in the mesh's bounding
box (a nearer, easier set); the pysdf package did not build here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ngpkit.errors import DatasetError
from ngpkit.ops.mesh_sdf import PreparedMesh, prepare_mesh, signed_distance, winding_number

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


def load_mesh(path: str | Path):
    """Read a triangle mesh with trimesh; raises DatasetError naming the file when it is unusable."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise DatasetError(f"{path}: unsupported mesh format '{path.suffix}' (use {', '.join(MESH_SUFFIXES)})")
    try:
        # process=False: trimesh's processing drops non-finite vertices and the faces using them,
        # which would hide a broken file; check the raw vertices first, then merge and clean
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for corrupt files
        raise DatasetError(f"{path}: unreadable mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DatasetError(f"{path}: the file holds no triangles")
    finite = np.isfinite(np.asarray(mesh.vertices)).all(axis=1)
    if not finite.all():
        bad = np.nonzero(~finite)[0]
        raise DatasetError(f"{path}: {len(bad)} of {len(finite)} vertices have non-finite coordinates (NaN or "
                           f"infinite), e.g. {np.asarray(mesh.vertices)[bad[0]].tolist()}")
    mesh.process(validate=False)  # merge duplicate vertices, as the loader's processing does
    keep = mesh.nondegenerate_faces()
    if not keep.any():
        raise DatasetError(f"{path}: every face is degenerate (zero area)")
    if not keep.all():
        mesh.update_faces(keep)
        mesh.remove_unreferenced_vertices()
    if float(np.ptp(mesh.vertices, axis=0).max()) <= 0.0:
        raise DatasetError(f"{path}: the mesh has zero extent")
    return mesh


@dataclass
class MeshNormalization:
    """unit = (x − center) · scale + 0.5; the mesh's longest side becomes 1 − 2·margin."""

    center: tuple[float, float, float]
    scale: float

    @classmethod
    def fit(cls, vertices: np.ndarray, margin: float = 0.05) -> MeshNormalization:
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        extent = float((hi - lo).max())
        return cls(center=tuple(float(c) for c in (lo + hi) / 2), scale=(1.0 - 2.0 * margin) / extent)

    def to_unit(self, x: np.ndarray | torch.Tensor):
        c = torch.tensor(self.center, dtype=x.dtype) if isinstance(x, torch.Tensor) else np.asarray(self.center)
        return (x - c) * self.scale + 0.5

    def from_unit(self, u: np.ndarray | torch.Tensor):
        c = torch.tensor(self.center, dtype=u.dtype) if isinstance(u, torch.Tensor) else np.asarray(self.center)
        return (u - 0.5) / self.scale + c


class MeshSDF:
    """Exact signed distance (negative inside) to a triangle mesh given in unit-cube coordinates."""

    def __init__(self, vertices: np.ndarray | torch.Tensor, faces: np.ndarray | torch.Tensor, sign: str = "auto"):
        self.vertices = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
        self.faces = torch.as_tensor(np.asarray(faces), dtype=torch.int64)
        self.sign = sign
        self.prepared: PreparedMesh = prepare_mesh(self.vertices, self.faces)
        tri = self.prepared.tri.to(torch.float64)
        areas = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1) * 0.5
        cdf = torch.cumsum(areas, 0)
        self._area_cdf = (cdf / cdf[-1]).to(torch.float64)

    @classmethod
    def from_file(cls, path: str | Path, margin: float = 0.05, sign: str = "auto") -> tuple[MeshSDF, MeshNormalization]:
        """Load, normalise into [0, 1]^3 and prepare a mesh file."""
        mesh = load_mesh(path)
        norm = MeshNormalization.fit(np.asarray(mesh.vertices), margin)
        return cls(norm.to_unit(np.asarray(mesh.vertices)), np.asarray(mesh.faces), sign), norm

    @property
    def closed(self) -> bool:
        """True when every edge is shared by exactly two consistently oriented faces."""
        return self.prepared.closed

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        return signed_distance(points, self.prepared, self.sign)[0]

    def winding_number(self, points: torch.Tensor) -> torch.Tensor:
        return winding_number(points, self.prepared)

    def sample_surface(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n points uniform over the surface area (face by area via the inverse CDF, then uniform
        barycentrics)."""
        u = torch.rand(n, generator=generator, dtype=torch.float64)
        face = torch.searchsorted(self._area_cdf, u, right=True).clamp_(max=self._area_cdf.numel() - 1)
        r = torch.rand(n, 2, generator=generator)
        s = r[:, :1].sqrt()
        w0, w1, w2 = 1.0 - s, s * (1.0 - r[:, 1:]), s * r[:, 1:]
        tri = self.prepared.tri[face]
        return w0 * tri[:, 0] + w1 * tri[:, 1] + w2 * tri[:, 2]

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices.numpy(), self.faces.numpy(), process=False)
