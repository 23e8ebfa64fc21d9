"""Meshes and point clouds from a trained radiance field (NeRF or Instant-NGP run).

Mesh: density sampled on a grid over the scene AABB in chunks (R = 512 fits in memory), marching
cubes at a density threshold (scikit-image, via export/marching.py), vertex colours from the
radiance field looking along the inward normal, optional removal of small disconnected pieces.
Point cloud: rendered depth of training views, back-projected, with the rendered colours.
Both are written in the dataset's own world frame (the run's normalisation is undone).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ngpkit.cameras import generate_rays
from ngpkit.errors import NgpError
from ngpkit.export.marching import marching_cubes, sample_grid, write_mesh
from ngpkit.runio import atomic_write_bytes
from ngpkit.tasks.radiance import export_box, image_pixels


def _to_world(points: np.ndarray, scene) -> np.ndarray:
    """Undo the scene normalisation: method frame -> dataset world frame."""
    inv = np.linalg.inv(scene.normalization.matrix().numpy())
    return points @ inv[:3, :3].T + inv[:3, 3]


def _vertex_colors(task, vertices: np.ndarray, normals: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    colors = []
    for i in range(0, len(vertices), chunk):
        p = torch.as_tensor(vertices[i : i + chunk], dtype=torch.float32)
        d = -torch.as_tensor(normals[i : i + chunk], dtype=torch.float32)
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        colors.append(task.query(p, d)[1].clamp(0, 1).numpy())
    rgb = np.concatenate(colors) if colors else np.zeros((0, 3), np.float32)
    return np.concatenate([(rgb * 255 + 0.5).astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], 1)


def extract_radiance_mesh(task, resolution: int = 256, threshold: float = 10.0, min_piece: float = 0.0):
    """A trimesh.Trimesh of {density > threshold} with vertex colours, in the dataset's frame.

    min_piece: drop connected pieces with fewer than this fraction of the largest piece's faces.
    """
    import trimesh

    lo, hi = export_box(task)
    dirs = torch.tensor([[0.0, 0.0, -1.0]])

    def density(points: torch.Tensor) -> torch.Tensor:
        return task.query(points, dirs.expand(points.shape[0], 3))[0]

    volume = sample_grid(density, resolution, tuple(lo), tuple(hi))
    vmin, vmax = float(volume.min()), float(volume.max())
    if not vmin < threshold < vmax:
        raise NgpError(f"--threshold {threshold:g} is outside the density range of this field "
                       f"({vmin:.4g} .. {vmax:.4g}); choose a value inside it")
    verts, faces = marching_cubes(-volume, -threshold, tuple(lo), tuple(hi))
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if min_piece > 0 and len(mesh.faces):
        pieces = mesh.split(only_watertight=False)
        largest = max(len(p.faces) for p in pieces)
        kept = [p for p in pieces if len(p.faces) >= min_piece * largest]
        mesh = trimesh.util.concatenate(kept)
    colors = _vertex_colors(task, np.asarray(mesh.vertices, np.float32), np.asarray(mesh.vertex_normals, np.float32))
    world = _to_world(np.asarray(mesh.vertices, np.float64), task.scene)
    return trimesh.Trimesh(world, np.asarray(mesh.faces), vertex_colors=colors, process=False)


def export_mesh(task, out: Path, resolution: int = 256, threshold: float = 10.0, min_piece: float = 0.0) -> Path:
    mesh = extract_radiance_mesh(task, resolution, threshold, min_piece)
    return write_mesh(out, mesh)


@torch.no_grad()
def export_pointcloud(task, out: Path, every: int = 10, min_opacity: float = 0.9, max_points: int = 2_000_000) -> int:
    """Points from the rendered depth of every `every`-th training view, coloured; returns the count."""
    import trimesh

    if Path(out).suffix.lower() != ".ply":
        raise NgpError(f"{out}: point clouds are written as .ply")
    scene = task.scene
    points, colors = [], []
    for index in scene.splits["train"][:: max(every, 1)]:
        index = int(index)
        out_view = task.render_view(scene, index)
        w, h = int(scene.cameras.width[index]), int(scene.cameras.height[index])
        px, py = image_pixels(w, h)
        o, d = generate_rays(scene.cameras, index, px, py, normalize=task.normalize_dirs)
        opacity = out_view["opacity"].reshape(-1)
        # depth is the weight-summed distance; divide by opacity for the expected surface distance
        depth = out_view["depth"].reshape(-1) / np.maximum(opacity, 1e-6)
        keep = opacity > min_opacity
        p = o.numpy()[keep] + d.numpy()[keep] * depth[keep, None]
        points.append(p)
        colors.append(out_view["rgb"].reshape(-1, 3)[keep])
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    if len(pts) == 0:
        raise NgpError("no rendered pixel is opaque enough to make a point; lower --min-opacity")
    rgb = np.concatenate(colors)
    if len(pts) > max_points:
        pick = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, rgb = pts[pick], rgb[pick]
    cloud = trimesh.PointCloud(_to_world(pts, scene), colors=(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    atomic_write_bytes(Path(out), cloud.export(file_type="ply"))
    return len(pts)
