"""Meshes and point clouds from a trained radiance field (NeRF or Instant-NGP run), through the
query protocol (`ngpkit.tasks.protocol.RadianceQuery`): density / colour queries, the field's
bounds, its frame, and whole-camera renders. Nothing here knows a task's internals.

Mesh: density sampled on a grid over the field's bounds in chunks, marching cubes at a density
threshold (`ngpkit.meshes.marching`), vertex colours from the field looking along the inward
normal, optional removal of small disconnected pieces. Point cloud: rendered depth of training
views, back-projected along each pixel's ray, with the rendered colours. Both are written in the
dataset's own world frame (the run's normalisation is undone).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ngpkit.cameras import CameraRig, generate_rays, image_pixels
from ngpkit.errors import NgpError
from ngpkit.memory import Need
from ngpkit.meshes.marching import marching_cubes, sample_grid, write_mesh
from ngpkit.meshes.pieces import keep_large_pieces
from ngpkit.runio import atomic_write_bytes
from ngpkit.tasks.protocol import RadianceQuery

GRID_VALUE_BYTES = 4  # a float32 density per grid point
GRID_COPIES = 2  # the sampled grid and its negation, which marching cubes reads (inside = below the level)
SURFACE_VERTEX_BYTES = 1000  # a vertex with its faces, normals, colours, trimesh's copies and pieces
SURFACE_VERTICES_PER_SLICE = 4  # vertices per R^2 grid points: a surface crossing the grid a few times


def mesh_needs(res: int) -> list[Need]:
    """The memory of a --res marching-cubes export: the grid (all of it at once, on the CPU,
    whatever the device) and an estimate of the surface's buffers."""
    points = float(res) ** 3
    return [Need("density grid", points * GRID_VALUE_BYTES, f"--res {res}: {points:,.0f} float32 points"),
            Need("its negated copy for marching cubes", points * GRID_VALUE_BYTES * (GRID_COPIES - 1)),
            Need("surface vertices and faces (estimate)",
                 float(res) ** 2 * SURFACE_VERTICES_PER_SLICE * SURFACE_VERTEX_BYTES)]


def _vertex_colors(field: RadianceQuery, vertices: np.ndarray, normals: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    colors = []
    for i in range(0, len(vertices), chunk):
        p = torch.as_tensor(vertices[i : i + chunk], dtype=torch.float32)
        d = -torch.as_tensor(normals[i : i + chunk], dtype=torch.float32)
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        # a vertex left without faces by decimation has no normal: look along -z there
        d = torch.where(torch.isfinite(d).all(dim=-1, keepdim=True) & (d.norm(dim=-1, keepdim=True) > 0.5), d,
                        torch.tensor([0.0, 0.0, -1.0]))
        colors.append(field.query(p, d)[1].clamp(0, 1).numpy())
    rgb = np.concatenate(colors) if colors else np.zeros((0, 3), np.float32)
    return np.concatenate([(rgb * 255 + 0.5).astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], 1)


def extract_radiance_mesh(field: RadianceQuery, resolution: int = 256, threshold: float = 10.0,
                          min_piece: float = 0.0, faces: int | None = None):
    """A trimesh.Trimesh of {density > threshold} with vertex colours, in the dataset's frame, and
    the number of pieces dropped. min_piece: drop connected pieces with fewer than this fraction
    of the largest piece's faces; faces: decimate to about this many faces (None: keep all)."""
    import trimesh

    from ngpkit.export.texture import decimate

    mesh, dropped = radiance_surface(field, resolution, threshold, min_piece)
    if faces is not None:
        mesh = trimesh.Trimesh(*decimate(np.asarray(mesh.vertices), np.asarray(mesh.faces), faces), process=False)
    colors = _vertex_colors(field, np.asarray(mesh.vertices, np.float32), np.asarray(mesh.vertex_normals, np.float32))
    world = field.normalization.points_to_world(np.asarray(mesh.vertices, np.float64))
    return trimesh.Trimesh(world, np.asarray(mesh.faces), vertex_colors=colors, process=False), dropped


def radiance_surface(field: RadianceQuery, resolution: int = 256, threshold: float = 10.0, min_piece: float = 0.0):
    """(the trimesh.Trimesh of {density > threshold} in the method's frame, the pieces dropped)."""
    import trimesh

    lo, hi = field.bounds()
    dirs = torch.tensor([[0.0, 0.0, -1.0]])

    def density(points: torch.Tensor) -> torch.Tensor:
        return field.query(points, dirs.expand(points.shape[0], 3))[0]

    volume = sample_grid(density, resolution, tuple(lo), tuple(hi))
    vmin, vmax = float(volume.min()), float(volume.max())
    if not vmin < threshold < vmax:
        raise NgpError(f"--threshold {threshold:g} is outside the density range of this field "
                       f"({vmin:.4g} .. {vmax:.4g}); choose a value inside it")
    verts, faces = marching_cubes(-volume, -threshold, tuple(lo), tuple(hi))
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if min_piece <= 0:
        return mesh, 0
    vertices, faces, dropped = keep_large_pieces(np.asarray(mesh.vertices), np.asarray(mesh.faces), min_piece)
    return trimesh.Trimesh(vertices, faces, process=False), dropped


def export_mesh(field: RadianceQuery, out: Path, resolution: int = 256, threshold: float = 10.0,
                min_piece: float = 0.0, faces: int | None = None) -> tuple[Path, int]:
    """Write the mesh (PLY / OBJ by suffix, atomically); returns the path and the pieces dropped."""
    mesh, dropped = extract_radiance_mesh(field, resolution, threshold, min_piece, faces)
    return write_mesh(out, mesh), dropped


def export_textured_mesh(field: RadianceQuery, out: Path, resolution: int = 256, threshold: float = 10.0,
                         min_piece: float = 0.0, faces: int | None = None,
                         texture_size: int = 2048) -> tuple[list[Path], int, int]:
    """The surface decimated to about `faces` faces, unwrapped, and its texture baked from the
    field (`ngpkit.export.texture`), written as GLB or OBJ + MTL + PNG by `out`'s suffix; returns
    (the files written, the pieces dropped, the faces kept)."""
    from ngpkit.export.texture import check_output, field_colors, texture_mesh, write_textured

    check_output(out, texture_size)
    surface, dropped = radiance_surface(field, resolution, threshold, min_piece)
    mesh = texture_mesh(field_colors(field), np.asarray(surface.vertices, np.float64),
                        np.asarray(surface.faces, np.int64), faces, texture_size)
    return write_textured(mesh, out, field.normalization.points_to_world), dropped, len(mesh.faces)


@torch.no_grad()
def view_points(field: RadianceQuery, rig: CameraRig, index: int, min_opacity: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """(points (P, 3) in the dataset's frame, colours (P, 3)) of training view `index` of `rig`:
    each pixel whose rendered opacity exceeds `min_opacity`, at its expected surface distance."""
    cams = rig.cameras
    out = field.render_camera(cams, index, float(rig.near[index]), float(rig.far[index]))
    px, py = image_pixels(int(cams.width[index]), int(cams.height[index]))
    origins, dirs = generate_rays(cams, index, px, py, normalize=True)
    rot = np.asarray(field.normalization.rotation, dtype=np.float64)
    world_o = field.normalization.points_to_world(origins.double().numpy())
    world_d = dirs.double().numpy() @ rot  # R^T d per row: unit directions in the dataset's frame
    opacity = out["opacity"].reshape(-1)
    # depth is the weight-summed distance; divide by opacity for the expected surface distance
    depth = out["depth"].reshape(-1) / np.maximum(opacity, 1e-6)
    keep = opacity > min_opacity
    return world_o[keep] + world_d[keep] * depth[keep, None], out["rgb"].reshape(-1, 3)[keep]


def export_pointcloud(field: RadianceQuery, rig: CameraRig, out: Path, every: int = 10, min_opacity: float = 0.9,
                      max_points: int = 2_000_000) -> int:
    """Points from the rendered depth of every `every`-th training view, coloured; returns the count."""
    import trimesh

    if Path(out).suffix.lower() != ".ply":
        raise NgpError(f"{out}: point clouds are written as .ply")
    points, colors = [], []
    for index in range(0, len(rig), max(every, 1)):
        p, c = view_points(field, rig, index, min_opacity)
        points.append(p)
        colors.append(c)
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    if len(pts) == 0:
        raise NgpError("no rendered pixel is opaque enough to make a point; lower --min-opacity")
    rgb = np.concatenate(colors)
    if len(pts) > max_points:
        pick = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, rgb = pts[pick], rgb[pick]
    cloud = trimesh.PointCloud(pts, colors=(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    atomic_write_bytes(Path(out), cloud.export(file_type="ply"))
    return len(pts)
