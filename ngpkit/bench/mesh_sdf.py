"""Throughput of the mesh signed-distance kernel: queries per second, median of several runs.

`python -m ngpkit.bench.mesh_sdf [MESH] [--points N]`. The mesh (an icosphere of 20,480
faces when none is given) is normalised into the unit cube as the SDF task does; three point
sets: uniform in the cube, near the surface (surface samples + N(0, 0.01²)), and the SDF task's
training mix (1/8 uniform, the rest near the surface with σ = 0.01 and 0.001).
"""

from __future__ import annotations

import argparse
import json

import torch

from ngpkit.bench.timing import median_seconds
from ngpkit.ops.mesh_sdf import signed_distance


def bench(mesh_path: str | None = None, n_points: int = 1_000_000, repeats: int = 3,
          signs: tuple[str, ...] = ("auto", "pseudonormal", "winding")) -> dict:
    from ngpkit.meshes.sdf import MeshSDF
    from ngpkit.tasks.sdf import sample_training_points

    if mesh_path is None:
        import trimesh

        sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.45)
        gt = MeshSDF(sphere.vertices + 0.5, sphere.faces)
        name = "icosphere (20,480 faces)"
    else:
        gt, _ = MeshSDF.from_file(mesh_path)
        name = str(mesh_path)
    g = torch.Generator().manual_seed(0)
    sets = {
        "uniform": torch.rand(n_points, 3, generator=g),
        "near_surface": (gt.sample_surface(n_points, g) + 0.01 * torch.randn(n_points, 3, generator=g)).clamp(0, 1),
        "training_mix": sample_training_points(gt, n_points, 0.125, (0.01, 0.001), g),
    }
    result: dict = {"mesh": name, "faces": int(gt.faces.shape[0]), "closed": gt.closed, "points": n_points,
                    "threads": torch.get_num_threads(), "queries_per_s": {}}
    for sign in signs:
        for set_name, pts in sets.items():
            seconds = median_seconds(lambda: signed_distance(pts, gt.prepared, sign), repeats)
            result["queries_per_s"][f"{sign}/{set_name}"] = n_points / seconds
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mesh", nargs="?", help="mesh file (default: an icosphere)")
    p.add_argument("--points", type=int, default=1_000_000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    result = bench(args.mesh, args.points, args.repeats)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
