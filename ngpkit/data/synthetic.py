"""A deterministic synthetic Blender-format dataset with exact ground truth.

The scene: three spheres and two boxes (one rotated) inside [-1, 1]^3, some overlapping, with
procedural textures in world coordinates (stripes on the central sphere, a checker on one box),
Lambert shading with hard shadows from a fixed directional light plus a Blinn-Phong specular
term (view-dependent), on a transparent background. It is ray-traced analytically with numpy,
so geometry (`scene_sdf`), depth and colour (`trace`) are known exactly and tests of NeRF, SDF
and mesh code can compare against them.

`generate` writes what nerf_synthetic ships: transforms_{train,val,test}.json with
camera_angle_x and per-frame file_path ("./train/r_0", no extension) and transform_matrix
(camera-to-world, OpenGL axes, z up), RGBA PNGs (straight alpha, 2x2 supersampled), and a
float32 depth map per view (`depth_path`, .npy, H x W): the distance along the unit ray through
the pixel centre to the first surface, 0 where that ray misses (json key depth_type
"ray_distance").

`textured=True` (for structure-from-motion tests such as `ngp process`) multiplies every albedo
by a strong multi-octave colour value noise in world coordinates and puts the scene inside an
opaque, noise-textured backdrop sphere of radius BACKDROP_RADIUS, so SIFT finds features
everywhere and every pixel is opaque; the default (untextured) output is unchanged.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from ngpkit.errors import NgpError
from ngpkit.runio import temp_sibling

CAMERA_ANGLE_X = 0.6911112070083618  # as in nerf_synthetic
CAMERA_RADIUS = 4.0
AABB = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
LIGHT_DIR = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])  # towards the light
AMBIENT, DIFFUSE = 0.3, 0.7
_EPS = 1e-6  # smallest accepted hit distance
_SHADOW_OFFSET = 1e-4  # shadow rays start this far off the surface
_CHUNK = 1 << 16  # rays traced at once (keeps temporaries in cache)
BACKDROP_RADIUS = 6.0  # textured scenes: an opaque sphere around everything, cameras inside
_NOISE_CELLS = ((0.2, 0.45), (0.08, 0.33), (0.04, 0.22))  # (cell size, weight) of the octaves
_BACKDROP_CELL_SCALE = 2.0  # the backdrop is seen from about twice as far as the primitives
SKY_FEATURE = 0.8  # sky spheres (forward-facing and 360 layouts): noise cells scale as radius / this by default


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Primitives: (centre, radius | half-size + rotation (columns = box axes in world), material).
SPHERES = (
    (np.array([0.0, 0.0, 0.05]), 0.5, 0),  # central, striped
    (np.array([0.42, 0.32, 0.3]), 0.3, 1),  # overlaps the central sphere, glossy red
    (np.array([-0.55, -0.35, -0.3]), 0.27, 2),  # green
)
BOXES = (
    (np.array([-0.3, 0.5, -0.35]), np.array([0.35, 0.2, 0.25]), _rot_z(math.radians(30.0)), 3),  # checker
    (np.array([0.35, -0.45, -0.45]), np.array([0.3, 0.3, 0.15]), np.eye(3), 4),  # overlaps the central sphere
)
# Materials: (specular strength, Blinn-Phong exponent); albedo comes from `_albedo`.
MATERIALS = ((0.25, 24.0), (0.6, 60.0), (0.25, 20.0), (0.15, 12.0), (0.35, 32.0))
_PLAIN = {1: (0.85, 0.15, 0.12), 2: (0.2, 0.7, 0.3), 4: (0.3, 0.45, 0.8)}


# --- geometry -------------------------------------------------------------------------------


def sphere_sdf(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    return np.linalg.norm(points - centre, axis=-1) - radius


def box_sdf(points: np.ndarray, centre: np.ndarray, half: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Exact signed distance to an oriented box (`rot` columns are its axes in world)."""
    q = np.abs((points - centre) @ rot) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def scene_sdf(points: np.ndarray) -> np.ndarray:
    """Signed distance [...] of points [..., 3] to the union of the primitives (min of their
    exact SDFs): exact outside the union and on its surface; inside, where primitives overlap,
    its magnitude is a lower bound of the true distance (the sign is always exact)."""
    points = np.asarray(points, dtype=np.float64)
    d = np.full(points.shape[:-1], np.inf)
    for c, r, _ in SPHERES:
        d = np.minimum(d, sphere_sdf(points, c, r))
    for c, h, rot, _ in BOXES:
        d = np.minimum(d, box_sdf(points, c, h, rot))
    return d


def _sphere_hit(o: np.ndarray, d: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """First hit distance > _EPS along unit rays, inf on a miss."""
    oc = o - centre
    b = np.einsum("ij,ij->i", oc, d)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - radius * radius)
    root = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = -b - root, -b + root
    t = np.where(t0 > _EPS, t0, np.where(t1 > _EPS, t1, np.inf))
    return np.where(disc >= 0.0, t, np.inf)


def _box_hit(o: np.ndarray, d: np.ndarray, centre, half, rot) -> np.ndarray:
    """First hit distance > _EPS along unit rays with an oriented box, inf on a miss; only rays
    that reach the box's bounding sphere run the slab test."""
    t = np.full(len(o), np.inf)
    near = np.isfinite(_sphere_hit(o, d, centre, float(np.linalg.norm(half)) * (1.0 + 1e-9)))
    near |= np.einsum("ij,ij->i", o - centre, o - centre) <= float(half @ half)
    if near.any():
        t[near] = _slab_hit(o[near], d[near], centre, half, rot)
    return t


def _slab_hit(o: np.ndarray, d: np.ndarray, centre, half, rot) -> np.ndarray:
    """Slab-method first hit distance > _EPS with an oriented box, inf on a miss."""
    ol = (o - centre) @ rot
    dl = d @ rot
    # A zero component becomes a tiny one of the same sign: its slab then spans +-1e300, which
    # is the limit the slab test wants, without inf - inf or 0/0.
    dl = np.where(np.abs(dl) < 1e-300, 1e-300, dl)
    inv = 1.0 / dl
    t1, t2 = (-half - ol) * inv, (half - ol) * inv
    t_lo = np.minimum(t1, t2).max(axis=-1)
    t_hi = np.maximum(t1, t2).min(axis=-1)
    t = np.where(t_lo > _EPS, t_lo, t_hi)
    return np.where((t_hi >= t_lo) & (t_hi > _EPS), t, np.inf)


def _first_hit(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance [N] (inf on a miss) and the index of the primitive hit [N] (spheres
    first, then boxes; -1 on a miss)."""
    ts = [_sphere_hit(o, d, c, r) for c, r, _ in SPHERES]
    ts += [_box_hit(o, d, c, h, rot) for c, h, rot, _ in BOXES]
    ts = np.stack(ts)
    prim = ts.argmin(axis=0)
    t = ts[prim, np.arange(ts.shape[1])]
    return t, np.where(np.isfinite(t), prim, -1)


# --- shading --------------------------------------------------------------------------------


def _albedo(material: int, p: np.ndarray) -> np.ndarray:
    if material == 0:  # smooth stripes across the central sphere
        s = 0.5 + 0.5 * np.sin(2.0 * math.pi * 3.0 * (p[:, 2] + 0.3 * p[:, 0]))
        a, b = np.array([0.95, 0.8, 0.25]), np.array([0.15, 0.3, 0.75])
        return a + s[:, None] * (b - a)
    if material == 3:  # world-space checker, offset so no box face lies on a cell boundary
        cell = np.floor((p + 0.05) / 0.15).astype(np.int64).sum(axis=-1) & 1
        return np.where(cell[:, None] == 1, np.array([0.92, 0.9, 0.84]), np.array([0.3, 0.22, 0.2]))
    return np.broadcast_to(np.asarray(_PLAIN[material]), p.shape)


def _lattice_hash(i: np.ndarray) -> np.ndarray:
    """Three values in [0, 1] per integer lattice point i [..., 3] (bits of one integer hash)."""
    n = (i[..., 0] * 73856093) ^ (i[..., 1] * 19349663) ^ (i[..., 2] * 83492791)
    n = (n ^ (n >> 13)) * 1274126177
    n = n ^ (n >> 16)
    return np.stack([(n >> s) & 0xFFFF for s in (0, 16, 32)], axis=-1).astype(np.float64) / 65535.0


def _value_noise(p: np.ndarray, cell: float) -> np.ndarray:
    """Smoothly interpolated colour lattice noise [N, 3] in [0, 1] at points p [N, 3]."""
    q = p / cell
    base = np.floor(q).astype(np.int64)
    f = q - base
    f = f * f * (3.0 - 2.0 * f)
    out = np.zeros((len(p), 3))
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner)
        w = np.prod(np.where(c == 1, f, 1.0 - f), axis=-1)
        out += w[:, None] * _lattice_hash(base + c)
    return out


def texture(p: np.ndarray, cell_scale: float = 1.0) -> np.ndarray:
    """Multi-octave colour noise [N, 3] in [0, 1] at world points p [N, 3] (textured scenes)."""
    rgb = sum(weight * _value_noise(p, cell * cell_scale) for cell, weight in _NOISE_CELLS)
    return np.clip((rgb - 0.5) * 2.5 + 0.5, 0.0, 1.0)  # octave sums cluster about 0.5: stretch


def _backdrop(o: np.ndarray, d: np.ndarray, radius: float = BACKDROP_RADIUS,
              cell_scale: float = _BACKDROP_CELL_SCALE) -> tuple[np.ndarray, np.ndarray]:
    """Distance to and colour of a textured backdrop sphere about the origin for rays starting
    inside it (textured scenes: BACKDROP_RADIUS; the forward-facing and 360 layouts: a far sky)."""
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - radius**2
    t = -b + np.sqrt(np.maximum(b * b - c, 0.0))
    rgb = 0.1 + 0.85 * texture(o + t[:, None] * d, cell_scale)
    return t, rgb


def _normals(p: np.ndarray, prim: np.ndarray) -> np.ndarray:
    n = np.zeros_like(p)
    for k, (c, r, _) in enumerate(SPHERES):
        m = prim == k
        n[m] = (p[m] - c) / r
    for k, (c, h, rot, _) in enumerate(BOXES):
        m = prim == len(SPHERES) + k
        local = (p[m] - c) @ rot / h
        axis = np.abs(local).argmax(axis=-1)
        nl = np.zeros_like(local)
        nl[np.arange(len(axis)), axis] = np.sign(local[np.arange(len(axis)), axis])
        n[m] = nl @ rot.T
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _material_of(prim: np.ndarray) -> np.ndarray:
    table = np.array([m for *_, m in SPHERES] + [m for *_, m in BOXES] + [-1])
    return table[prim]  # prim -1 picks the trailing -1


def _trace_chunk(o: np.ndarray, d: np.ndarray, textured: bool = False):
    t, prim = _first_hit(o, d)
    hit = prim >= 0
    normal = np.zeros_like(o)
    rgb = np.zeros_like(o)
    if hit.any():
        oh, dh, th, ph = o[hit], d[hit], t[hit], prim[hit]
        p = oh + th[:, None] * dh
        n = _normals(p, ph)
        # a ray starting inside a primitive sees its inner side: face the normal to the viewer
        n = np.where((np.einsum("ij,ij->i", n, dh) > 0)[:, None], -n, n)
        shadow_t, _ = _first_hit(p + _SHADOW_OFFSET * n, np.broadcast_to(LIGHT_DIR, p.shape))
        lit = np.isinf(shadow_t)
        n_dot_l = np.maximum(n @ LIGHT_DIR, 0.0) * lit
        half = LIGHT_DIR - dh
        half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
        n_dot_h = np.maximum(np.einsum("ij,ij->i", n, half), 0.0)
        mat = _material_of(ph)
        colour = np.empty_like(p)
        for m, (ks, shininess) in enumerate(MATERIALS):
            sel = mat == m
            if sel.any():
                albedo = _albedo(m, p[sel])
                if textured:
                    albedo = np.clip(albedo * (0.25 + 1.1 * texture(p[sel])), 0.0, 1.0)
                spec = ks * n_dot_h[sel] ** shininess * (n_dot_l[sel] > 0)
                colour[sel] = albedo * (AMBIENT + DIFFUSE * n_dot_l[sel, None]) + spec[:, None]
        normal[hit] = n
        rgb[hit] = np.clip(colour, 0.0, 1.0)
    return t, normal, rgb, hit.astype(np.float64)


def _bounding_radius() -> float:
    radii = [np.linalg.norm(c) + r for c, r, _ in SPHERES]
    radii += [np.linalg.norm(c) + np.linalg.norm(h) for c, h, _, _ in BOXES]
    return float(max(radii)) * (1.0 + 1e-9)


_BOUND = _bounding_radius()  # every primitive lies inside this sphere around the origin


def _trace_culled(o: np.ndarray, d: np.ndarray, textured: bool = False, sky: float | None = None,
                  sky_feature: float = SKY_FEATURE):
    """`_trace_chunk` on only the rays that reach the scene's bounding sphere (textured, or a
    `sky` radius: the other rays, and those that miss, end on the backdrop of that radius, its
    noise cells scaled by sky / sky_feature)."""
    b = np.einsum("ij,ij->i", o, d)
    reach = (b * b - np.einsum("ij,ij->i", o, o) + _BOUND * _BOUND >= 0.0) & (
        (b < 0.0) | (np.einsum("ij,ij->i", o, o) <= _BOUND * _BOUND)
    )
    t = np.full(len(o), np.inf)
    normal, rgb, alpha = np.zeros_like(o), np.zeros_like(o), np.zeros(len(o))
    if reach.any():
        t[reach], normal[reach], rgb[reach], alpha[reach] = _trace_chunk(o[reach], d[reach], textured)
    if textured or sky is not None:
        miss = alpha == 0
        if miss.any():
            backdrop = (BACKDROP_RADIUS, _BACKDROP_CELL_SCALE) if sky is None else (sky, sky / sky_feature)
            t[miss], rgb[miss] = _backdrop(o[miss], d[miss], *backdrop)
            normal[miss] = -d[miss]
            alpha[miss] = 1.0
    return t, normal, rgb, alpha


def trace(
    origins: np.ndarray, dirs: np.ndarray, textured: bool = False, sky: float | None = None,
    sky_feature: float = SKY_FEATURE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray-trace the scene: for rays [..., 3] return the distance t [...] to the first surface
    along the *normalized* direction (inf on a miss), the outward unit normal [..., 3], the
    shaded colour rgb [..., 3] in [0, 1] and alpha [...] (1 on a hit, 0 on a miss; normal and
    rgb are 0 there). textured: the noise-textured variant, where every ray ends on a surface
    (the backdrop when it misses the primitives), so alpha is 1; `sky`: rays that miss end on a
    textured sky sphere of that radius instead (alpha 1 too), its noise cells radius / sky_feature."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    o, d = np.broadcast_arrays(o, d)
    shape = o.shape[:-1]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    outs = [_trace_culled(o[s : s + _CHUNK], d[s : s + _CHUNK], textured, sky, sky_feature) for s in range(0, len(o), _CHUNK)]
    if not outs:
        outs = [_trace_culled(o, d, textured, sky, sky_feature)]
    t, n, rgb, a = (np.concatenate(parts) for parts in zip(*outs))
    return t.reshape(shape), n.reshape(*shape, 3), rgb.reshape(*shape, 3), a.reshape(shape)


# --- cameras and images ---------------------------------------------------------------------


def camera_poses(views: int, seed: int = 0, radius: float = CAMERA_RADIUS) -> np.ndarray:
    """Camera-to-world matrices (views, 4, 4) on a sphere of `radius` looking at the origin, z up:
    a Fibonacci spiral over heights z/radius in [-0.2, 1) (mostly the upper hemisphere), whose
    starting azimuth comes from `seed`."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2.0 * math.pi)
    i = np.arange(views) + 0.5
    z = -0.2 + 1.2 * i / views
    azim = phase + i * math.pi * (3.0 - math.sqrt(5.0))  # golden angle
    ring = np.sqrt(1.0 - z * z)
    eye = radius * np.stack([ring * np.cos(azim), ring * np.sin(azim), z], axis=-1)
    back = eye / np.linalg.norm(eye, axis=-1, keepdims=True)  # OpenGL +z points away from the view
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    up = np.cross(back, right)
    c2w = np.tile(np.eye(4), (views, 1, 1))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, up, back, eye
    return c2w


def _camera_dirs(res: int, focal: float, offsets: list[tuple[float, float]]) -> np.ndarray:
    """Camera-space (OpenGL) directions [S, res*res, 3] for sub-pixel offsets (ox, oy) in [0, 1)."""
    cols, rows = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64))
    out = []
    for ox, oy in offsets:
        x = (cols + ox - 0.5 * res) / focal
        y = (rows + oy - 0.5 * res) / focal
        out.append(np.stack([x, -y, -np.ones_like(x)], axis=-1).reshape(-1, 3))
    return np.stack(out)


def render_view(c2w: np.ndarray, res: int, supersample: int = 2, textured: bool = False,
                sky: float | None = None, sky_feature: float = SKY_FEATURE) -> tuple[np.ndarray, np.ndarray]:
    """RGBA uint8 [res, res, 4] (straight alpha, supersample^2 rays per pixel) and float32 depth
    [res, res] (ray distance through the pixel centre, 0 on a miss) of one view; `sky`,
    `sky_feature`: see `trace`."""
    focal = 0.5 * res / math.tan(0.5 * CAMERA_ANGLE_X)
    grid = [(k + 0.5) / supersample for k in range(supersample)]
    offsets = [(ox, oy) for oy in grid for ox in grid] + [(0.5, 0.5)]
    d_cam = _camera_dirs(res, focal, offsets)
    dirs = d_cam.reshape(-1, 3) @ c2w[:3, :3].T
    t, _, rgb, alpha = trace(np.broadcast_to(c2w[:3, 3], dirs.shape), dirs, textured, sky, sky_feature)
    s = len(offsets) - 1
    t = t.reshape(s + 1, res, res)
    rgb = rgb.reshape(s + 1, res, res, 3)[:s]
    alpha = alpha.reshape(s + 1, res, res)[:s]
    cover = alpha.mean(axis=0)
    premult = (rgb * alpha[..., None]).mean(axis=0)
    straight = np.where(cover[..., None] > 0, premult / np.maximum(cover[..., None], 1e-12), 0.0)
    rgba = np.concatenate([straight, cover[..., None]], axis=-1)
    rgba = np.round(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)
    depth = np.where(np.isfinite(t[s]), t[s], 0.0).astype(np.float32)
    return rgba, depth


def split_views(views: int, seed: int = 0) -> dict[str, np.ndarray]:
    """About 70/15/15 % train/val/test (at least one view each), assigned by a seeded shuffle."""
    if views < 3:
        raise NgpError(f"synthetic dataset: need at least 3 views (one per split), got {views}")
    n_val = n_test = max(1, round(0.15 * views))
    order = np.random.default_rng([seed, 1]).permutation(views)
    return {
        "train": np.sort(order[n_val + n_test :]),
        "val": np.sort(order[:n_val]),
        "test": np.sort(order[n_val : n_val + n_test]),
    }


def _is_replaceable(path: Path) -> bool:
    return path.is_dir() and (not any(path.iterdir()) or (path / "transforms_train.json").is_file()
                              or (path / "poses_bounds.npy").is_file())


def write_replacing(out: Path, write: Callable[[Path], None]) -> Path:
    """Call `write(tmp)` on a temporary sibling directory of `out`, then rename it to `out`
    (replacing an earlier dataset there), so an interrupted run never leaves a partial dataset."""
    out = Path(out)
    if out.exists() and not _is_replaceable(out):
        raise NgpError(f"{out}: exists and is not a dataset; refusing to overwrite it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(out, suffix=".tmp", directory=True)
    try:
        write(tmp)
        old = None
        if out.exists():
            old = temp_sibling(out, suffix=".old", directory=True)
            out.rename(old / "data")
        tmp.rename(out)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _write_blender(tmp: Path, res: int, views: int, seed: int, textured: bool) -> None:
    poses = camera_poses(views, seed)
    for split, indices in split_views(views, seed).items():
        (tmp / split).mkdir()
        frames = []
        for k, view in enumerate(indices):
            rgba, depth = render_view(poses[view], res, textured=textured)
            Image.fromarray(rgba, "RGBA").save(tmp / split / f"r_{k}.png")
            np.save(tmp / split / f"r_{k}_depth.npy", depth)
            frames.append(
                {
                    "file_path": f"./{split}/r_{k}",
                    "rotation": 0.0,
                    "transform_matrix": [[float(v) for v in row] for row in poses[view]],
                    "depth_path": f"./{split}/r_{k}_depth.npy",
                }
            )
        meta = {"camera_angle_x": CAMERA_ANGLE_X, "depth_type": "ray_distance", "frames": frames}
        (tmp / f"transforms_{split}.json").write_text(json.dumps(meta, indent=2) + "\n")


def generate(out: Path, res: int = 64, views: int = 24, seed: int = 0, textured: bool = False,
             layout: str = "object") -> Path:
    """Write the dataset to `out` (replacing an earlier dataset there) and return `out`.

    textured: the noise-textured scene inside a backdrop (see the module docstring), for tests
    of structure from motion. layout: "object" (Blender format, cameras on a sphere, transparent
    background), "forward-facing" / "360" (`ngpkit.data.synthetic_layouts`: LLFF format, opaque
    images with a far textured sky), or "handheld" (`ngpkit.data.synthetic_handheld`: a phone's
    arc close to a subject before a wall, instant-ngp format; `res` is the image width), or
    "turntable" (`ngpkit.data.synthetic_turntable`: the textured subject turning before a fixed
    camera and backdrop, LLFF format).

    Everything is written into a temporary sibling directory that is renamed into place at the
    end, so an interrupted run never leaves a partial dataset. Same arguments, same bytes.
    """
    if res < 1:
        raise NgpError(f"synthetic dataset: resolution must be positive, got {res}")
    if layout == "handheld":
        from ngpkit.data.synthetic_handheld import write_handheld

        if textured:
            raise NgpError("synthetic dataset: --textured does not apply to the handheld layout (its wall and room "
                           "are textured already)")
        split_views(views, seed)
        return write_replacing(out, lambda tmp: write_handheld(tmp, res, views, seed))
    if layout == "turntable":
        from ngpkit.data.synthetic_turntable import write_turntable

        if textured:
            raise NgpError("synthetic dataset: --textured does not apply to the turntable layout (it is textured already)")
        split_views(views, seed)
        return write_replacing(out, lambda tmp: write_turntable(tmp, res, views))
    if layout != "object":
        from ngpkit.data.synthetic_layouts import LAYOUTS, write_llff_layout

        if layout not in LAYOUTS:
            raise NgpError(f"synthetic dataset: layout '{layout}' is not one of {', '.join(LAYOUTS)}")
        split_views(views, seed)  # the same view-count check as every layout
        return write_replacing(out, lambda tmp: write_llff_layout(tmp, layout, res, views, seed, textured))
    split_views(views, seed)
    return write_replacing(out, lambda tmp: _write_blender(tmp, res, views, seed, textured))
