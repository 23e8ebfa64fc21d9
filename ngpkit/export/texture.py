"""Textured meshes from a trained radiance field: the marching-cubes surface (`ngpkit.export.geometry`)
decimated to a face budget (fast-simplification, quadric error), unwrapped into a UV atlas
(xatlas), and a texture baked from the field, written as one GLB or as OBJ + MTL + PNG.

The texture holds, at each texel, the colour the field shows looking at that surface point
along the inward normal (as the vertex colours of a plain mesh): the field's view-dependent
colour seen head-on, not a mean over the training views. Texels outside every chart take the
colour of their nearest chart texel (a few texels' dilation), so that bilinear lookups at chart
edges do not bleed in black.

Rasterising the atlas is written here (numpy, by triangle bounding boxes in chunks) rather than
with an OpenGL rasteriser, which a CPU-only machine may not have.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ngpkit.errors import NgpError
from ngpkit.runio import atomic_write_bytes
from ngpkit.tasks.protocol import RadianceQuery

FORMATS = ("glb", "obj")
# glTF's +Y is up; the datasets ngpkit reads put up on +Z (Blender, instant-ngp): x, y, z -> x, z, -y
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass
class TexturedMesh:
    """Vertices (V, 3) in the method's frame, faces (F, 3), per-vertex UVs (V, 2) in [0, 1]
    (v up, as glTF and OBJ read them), and the texture (S, S, 3) uint8, row 0 at v = 1."""

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    texture: np.ndarray


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """The mesh simplified to about `target_faces` faces (quadric error; unchanged if it has fewer)."""
    if target_faces < 4:
        raise NgpError(f"--faces must be at least 4, got {target_faces}")
    if len(faces) <= target_faces:
        return vertices, faces
    import fast_simplification

    v, f = fast_simplification.simplify(np.ascontiguousarray(vertices, np.float32),
                                        np.ascontiguousarray(faces, np.int32),
                                        target_reduction=1.0 - target_faces / len(faces))
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def uv_atlas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertex map (V',): the original vertex of each atlas vertex, faces (F, 3) into the atlas
    vertices, UVs (V', 2) in [0, 1]) of a UV atlas (xatlas: charts cut at seams, packed)."""
    import xatlas

    vmapping, indices, uvs = xatlas.parametrize(np.ascontiguousarray(vertices, np.float32),
                                                np.ascontiguousarray(faces, np.uint32))
    return np.asarray(vmapping, np.int64), np.asarray(indices, np.int64), np.asarray(uvs, np.float64)


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, size: int,
                 chunk: int = 1 << 21) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows (T,), columns (T,), (T, 4) [face, w0, w1, w2]) of every texel of a `size` x `size`
    texture whose centre lies in a triangle of the atlas: the face it lies in and its barycentric
    weights there (row 0 is v = 1); a triangle holding no texel centre gets the texel of its
    centroid, where no other triangle claims it. Faces are taken in groups whose bounding boxes hold about
    `chunk` texels, so memory stays bounded whatever the texture size."""
    tri = uvs[faces] * size  # (F, 3, 2) in texel units, x = u * size, y = (1 - v) * size
    tri[..., 1] = size - tri[..., 1]
    lo = np.floor(tri.min(axis=1) - 0.5).astype(np.int64).clip(0, size - 1)
    hi = np.ceil(tri.max(axis=1) - 0.5).astype(np.int64).clip(0, size - 1)
    extent = hi - lo + 1
    area = extent[:, 0] * extent[:, 1]
    rows, cols, found = [], [], []
    start = 0
    while start < len(faces):  # groups of faces whose bounding boxes hold about `chunk` texels
        end = start + max(1, int(np.searchsorted(np.cumsum(area[start:]), chunk)))
        ids = np.arange(start, min(end, len(faces)))
        counts = area[ids]
        face = np.repeat(ids, counts)
        offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        x = lo[face, 0] + offset % extent[face, 0]
        y = lo[face, 1] + offset // extent[face, 0]
        p = np.stack([x + 0.5, y + 0.5], axis=1)
        a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
        det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        safe = np.where(np.abs(det) > 1e-12, det, 1.0)
        w1 = ((p[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1])) / safe
        w2 = ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (p[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / safe
        w0 = 1.0 - w1 - w2
        inside = (np.abs(det) > 1e-12) & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        rows.append(y[inside])
        cols.append(x[inside])
        found.append(np.stack([face[inside], w0[inside], w1[inside], w2[inside]], axis=1))
        start = end
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4))
    rows_all, cols_all, hits = np.concatenate(rows), np.concatenate(cols), np.concatenate(found)
    # a triangle smaller than a texel may hold no texel centre: it gets the texel of its centroid
    missed = np.setdiff1d(np.arange(len(faces)), hits[:, 0].astype(np.int64))
    if len(missed):
        centre = tri[missed].mean(axis=1)
        rows_all = np.concatenate([rows_all, np.clip(centre[:, 1].astype(np.int64), 0, size - 1)])
        cols_all = np.concatenate([cols_all, np.clip(centre[:, 0].astype(np.int64), 0, size - 1)])
        hits = np.concatenate([hits, np.column_stack([missed, np.full((len(missed), 3), 1.0 / 3.0)])])
    # a texel on a shared edge is claimed by each triangle: keep the first
    _, first = np.unique(rows_all * size + cols_all, return_index=True)
    return rows_all[first], cols_all[first], hits[first]


def dilate(image: np.ndarray, filled: np.ndarray, passes: int = 8) -> np.ndarray:
    """`image` with texels outside `filled` given the mean of their filled 4-neighbours, grown
    `passes` texels out from the charts."""
    image, filled = image.astype(np.float32).copy(), filled.copy()
    for _ in range(passes):
        total = np.zeros_like(image)
        count = np.zeros(filled.shape, np.float32)
        for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
            total += np.roll(image * filled[..., None], shift, axis=axis)
            count += np.roll(filled.astype(np.float32), shift, axis=axis)
        grow = ~filled & (count > 0)
        image[grow] = total[grow] / count[grow, None]
        filled = filled | grow
    return image


def unit_normals(normal: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The interpolated normals (T, 3) made unit length; where they cancel (opposite vertex normals
    across a fold, a degenerate vertex), the face's own normal (T, 3, 3 corners), else +z: a zero
    direction would give the colour network a NaN to look along."""
    length = np.linalg.norm(normal, axis=1)
    bad = length < 1e-12
    if bad.any():
        tri = triangles[bad]
        normal, length = normal.copy(), length.copy()
        normal[bad] = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length[bad] = np.linalg.norm(normal[bad], axis=1)
        still = length < 1e-12
        normal[still], length[still] = (0.0, 0.0, 1.0), 1.0
    return normal / length[:, None]


def bake_texture(color_at: Callable[[np.ndarray, np.ndarray], np.ndarray], vertices: np.ndarray,
                 normals: np.ndarray, faces: np.ndarray, uvs: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8: at each texel inside the atlas, `color_at(points, inward dirs)` of
    its surface point (barycentric in its face; normal interpolated likewise), then dilated."""
    rows, cols, hits = rasterize_uv(uvs, faces, size)
    if len(rows) == 0:
        raise NgpError("the UV atlas covers no texel; raise --texture-size")
    corners = faces[hits[:, 0].astype(np.int64)]
    w = hits[:, 1:]
    points = np.einsum("tk,tkd->td", w, vertices[corners])
    normal = unit_normals(np.einsum("tk,tkd->td", w, normals[corners]), vertices[corners])
    image = np.zeros((size, size, 3), np.float32)
    image[rows, cols] = color_at(points, -normal)
    filled = np.zeros((size, size), bool)
    filled[rows, cols] = True
    return (np.clip(dilate(image, filled), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def field_colors(field: RadianceQuery, chunk: int = 1 << 16) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The field's colour at method-frame points seen along unit directions (numpy in and out)."""
    def color_at(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(points), chunk):
            p = torch.as_tensor(points[i:i + chunk], dtype=torch.float32)
            d = torch.as_tensor(dirs[i:i + chunk], dtype=torch.float32)
            out.append(field.query(p, d)[1].clamp(0, 1).numpy())
        return np.concatenate(out) if out else np.zeros((0, 3), np.float32)

    return color_at


def check_output(out: Path, size: int) -> None:
    """One-line errors for an output a textured mesh cannot be written as, before any work."""
    if Path(out).suffix.lower().lstrip(".") not in FORMATS:
        raise NgpError(f"{out}: a textured mesh is written as .glb or .obj")
    if size < 16 or size > 16384:
        raise NgpError(f"--texture-size must be in [16, 16384], got {size}")


def texture_mesh(color_at: Callable[[np.ndarray, np.ndarray], np.ndarray], vertices: np.ndarray, faces: np.ndarray,
                 faces_target: int | None, size: int) -> TexturedMesh:
    """Decimate (to `faces_target`, None: keep every face), unwrap and bake a mesh given in the
    frame `color_at` takes."""
    import trimesh

    if faces_target is not None:
        vertices, faces = decimate(vertices, faces, faces_target)
    normals = np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals, np.float64)
    vmap, atlas_faces, uvs = uv_atlas(vertices, faces)
    texture = bake_texture(color_at, vertices[vmap], normals[vmap], atlas_faces, uvs, size)
    return TexturedMesh(vertices[vmap], atlas_faces, uvs, texture)


def _trimesh(mesh: TexturedMesh, to_world: Callable[[np.ndarray], np.ndarray], rotate: np.ndarray | None):
    import trimesh
    from PIL import Image

    world = to_world(mesh.vertices)
    if rotate is not None:
        world = world @ rotate.T
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(mesh.texture),
                                                   metallicFactor=0.0, roughnessFactor=1.0)
    visual = trimesh.visual.TextureVisuals(uv=mesh.uvs, material=material)
    return trimesh.Trimesh(world, mesh.faces, visual=visual, process=False)


def write_textured(mesh: TexturedMesh, out: Path, to_world: Callable[[np.ndarray], np.ndarray]) -> list[Path]:
    """Write `mesh` (vertices mapped into the dataset's frame by `to_world`) as `out`: FILE.glb
    (one file, +Y up), or FILE.obj with FILE.mtl and FILE.png beside it (the dataset's frame);
    each file is written to a temporary name and renamed. Returns the files written."""
    out = Path(out)
    check_output(out, mesh.texture.shape[0])
    if out.suffix.lower() == ".glb":
        data = _trimesh(mesh, to_world, Z_UP_TO_Y_UP).export(file_type="glb")
        atomic_write_bytes(out, data)
        return [out]
    from PIL import Image
    from trimesh.exchange.obj import export_obj

    text, files = export_obj(_trimesh(mesh, to_world, None), include_texture=True, return_texture=True,
                             mtl_name=out.with_suffix(".mtl").name)
    png = out.with_suffix(".png")
    buffer = io.BytesIO()
    Image.fromarray(mesh.texture).save(buffer, format="PNG")
    written = []
    for name, data in files.items():  # the material file, naming trimesh's texture file: ours instead
        if name.endswith(".mtl"):
            lines = [line for line in data.decode().splitlines() if not line.startswith("map_")]
            data = ("\n".join(lines) + f"\nmap_Kd {png.name}\n").encode()
            atomic_write_bytes(out.with_suffix(".mtl"), data)
            written.append(out.with_suffix(".mtl"))
    atomic_write_bytes(png, buffer.getvalue())
    atomic_write_bytes(out, text.encode())
    return [out, *written, png]
