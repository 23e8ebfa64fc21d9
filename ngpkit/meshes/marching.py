"""Marching cubes of a scalar field on a regular grid, and atomic PLY / OBJ mesh files.

The field is sampled in chunks of points (so any resolution fits in memory), the surface is
extracted with scikit-image's Lewiner marching cubes, and the mesh is written through trimesh
to a temporary file that is then renamed.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ngpkit.errors import NgpError
from ngpkit.runio import atomic_write_bytes

MESH_FORMATS = {".ply": "ply", ".obj": "obj"}


def sample_grid(
    field: Callable[[torch.Tensor], torch.Tensor],
    resolution: int,
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0),
    hi: tuple[float, float, float] = (1.0, 1.0, 1.0),
    chunk: int = 1 << 18,
) -> np.ndarray:
    """field at the resolution^3 grid points spanning [lo, hi] (corners included): (R, R, R) float32, x-major."""
    if resolution < 2:
        raise NgpError(f"marching cubes: resolution must be at least 2, got {resolution}")
    axes = [torch.linspace(float(a), float(b), resolution) for a, b in zip(lo, hi)]
    out = np.empty((resolution,) * 3, dtype=np.float32)
    flat = out.reshape(-1)
    yz = torch.stack(torch.meshgrid(axes[1], axes[2], indexing="ij"), dim=-1).reshape(-1, 2)
    rows_per_chunk = max(1, chunk // yz.shape[0])
    with torch.no_grad():
        for i0 in range(0, resolution, rows_per_chunk):
            xs = axes[0][i0 : i0 + rows_per_chunk]
            pts = torch.cat(
                [xs.repeat_interleave(yz.shape[0])[:, None], yz.repeat(xs.shape[0], 1)], dim=1
            )
            values = field(pts).reshape(-1).float().cpu().numpy()
            flat[i0 * yz.shape[0] : i0 * yz.shape[0] + values.shape[0]] = values
    return out


def marching_cubes(
    volume: np.ndarray,
    level: float = 0.0,
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0),
    hi: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Iso-surface of a grid sampled at the corners of [lo, hi]: (vertices (V, 3), faces (F, 3)).

    Values below `level` are inside (an SDF's convention); faces wind counter-clockwise seen from
    outside, so normals point outward. Raises NgpError when the level is not crossed.
    """
    from skimage.measure import marching_cubes as skimage_mc

    vmin, vmax = float(np.nanmin(volume)), float(np.nanmax(volume))
    if not (vmin < level < vmax):
        raise NgpError(f"marching cubes: the field ({vmin:.4g} .. {vmax:.4g}) never crosses level {level}")
    res = np.array(volume.shape, dtype=np.float64)
    lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    spacing = (hi_a - lo_a) / (res - 1)
    verts, faces, _, _ = skimage_mc(volume, level=level, spacing=tuple(spacing), gradient_direction="descent")
    return verts + lo_a, faces.astype(np.int64)


def extract_mesh(
    field: Callable[[torch.Tensor], torch.Tensor],
    resolution: int = 256,
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0),
    hi: tuple[float, float, float] = (1.0, 1.0, 1.0),
    level: float = 0.0,
    chunk: int = 1 << 18,
    pad_value: float | None = None,
):
    """Sample `field` on a grid over [lo, hi] and return the welded trimesh.Trimesh of its level set.

    With `pad_value` (> level: outside) the grid gets one extra layer of that value on every side,
    so a surface that leaves the box is closed along the box instead of staying open.
    """
    import trimesh

    volume = sample_grid(field, resolution, lo, hi, chunk)
    lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if pad_value is not None:
        spacing = (hi_a - lo_a) / (resolution - 1)
        volume = np.pad(volume, 1, mode="constant", constant_values=np.float32(pad_value))
        lo_a, hi_a = lo_a - spacing, hi_a + spacing
    verts, faces = marching_cubes(volume, level, tuple(lo_a), tuple(hi_a))
    return trimesh.Trimesh(verts, faces, process=True)


def write_mesh(path: str | Path, mesh) -> Path:
    """Write a trimesh.Trimesh as PLY (binary) or OBJ, chosen by the suffix, atomically."""
    path = Path(path)
    fmt = MESH_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise NgpError(f"{path}: unsupported mesh format '{path.suffix}' (use .ply or .obj)")
    data = mesh.export(file_type=fmt)
    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
    return path
