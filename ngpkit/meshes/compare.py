"""Comparing meshes: the symmetric point-to-mesh Chamfer distance and a mesh's watertightness."""

from __future__ import annotations

import numpy as np
import torch

from ngpkit.meshes.sdf import MeshSDF
from ngpkit.ops.mesh_sdf import signed_distance


def mesh_report(mesh) -> dict:
    """Watertightness and connected components of a trimesh.Trimesh."""
    components = mesh.split(only_watertight=False)
    return {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            "watertight": bool(mesh.is_watertight), "components": int(len(components))}


def chamfer_distance(pred_mesh, gt: MeshSDF, samples: int = 100_000, seed: int = 0) -> float:
    """Symmetric point-to-mesh Chamfer distance: mean over `samples` area-uniform points of each
    mesh of the exact distance to the other mesh, summed over both directions."""
    g = torch.Generator().manual_seed(seed)
    faces = np.asarray(pred_mesh.faces)[pred_mesh.nondegenerate_faces()]  # marching cubes makes slivers
    pred = MeshSDF(np.asarray(pred_mesh.vertices, dtype=np.float32), faces, sign="unsigned")
    pred_pts = pred.sample_surface(samples, g)
    gt_pts = gt.sample_surface(samples, g)
    d_pg = signed_distance(pred_pts, gt.prepared, "unsigned")[0]
    d_gp = signed_distance(gt_pts, pred.prepared, "unsigned")[0]
    return float(d_pg.mean() + d_gp.mean())
