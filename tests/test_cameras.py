"""Camera models, ray generation, ray/box intersection and NDC against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ngpkit.cameras import (
    OPENCV,
    OPENCV_FISHEYE,
    PINHOLE,
    Cameras,
    all_pixel_rays,
    focal_from_fov,
    fov_from_focal,
    generate_rays,
    ndc_rays,
    pixel_directions_camera,
    project_points,
    ray_aabb,
)

MODELS = {
    "pinhole": (PINHOLE, [0.0] * 6),
    # k1 k2 p1 p2 k3 k4: a typical wide-angle calibration (barrel distortion)
    "opencv": (OPENCV, [-0.28, 0.09, 1.2e-3, -8e-4, -0.012, 0.0]),
    # fisheye k1 k2 k3 k4 in the k1 k2 k3 k4 slots (p1 p2 unused)
    "fisheye": (OPENCV_FISHEYE, [0.05, -0.01, 0.0, 0.0, 0.004, -0.0007]),
}


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL camera-to-world matrix at `eye` looking at `target`."""
    back = eye - target
    back = back / np.linalg.norm(back)
    right = np.cross(np.asarray(up), back)
    right /= np.linalg.norm(right)
    upv = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, upv, back, eye
    return c2w


def random_cameras(model: int, dist, n: int, rng: np.random.Generator) -> Cameras:
    eyes = rng.normal(size=(n, 3))
    eyes = 4.0 * eyes / np.linalg.norm(eyes, axis=1, keepdims=True)
    c2w = np.stack([look_at(e, rng.uniform(-0.3, 0.3, 3)) for e in eyes])
    width, height = 640, 480
    return Cameras.create(
        c2w,
        fx=rng.uniform(400, 520, n),
        fy=rng.uniform(400, 520, n),
        cx=width / 2 + rng.uniform(-8, 8, n),
        cy=height / 2 + rng.uniform(-8, 8, n),
        width=width,
        height=height,
        model=model,
        dist=dist,
    )


def points_in_front(cameras: Cameras, view: torch.Tensor, max_angle: float, rng: np.random.Generator):
    """World points at depth 1..6 within `max_angle` of each camera's axis."""
    n = view.shape[0]
    angle = rng.uniform(0, max_angle, n)
    azim = rng.uniform(0, 2 * math.pi, n)
    dist = rng.uniform(1.0, 6.0, n)
    d_cam = np.stack([np.sin(angle) * np.cos(azim), np.sin(angle) * np.sin(azim), -np.cos(angle)], -1)
    c2w = cameras.c2w[view].double().numpy()
    p = np.einsum("nij,nj->ni", c2w[:, :3, :3], d_cam * dist[:, None]) + c2w[:, :3, 3]
    return torch.from_numpy(p)


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_project_then_unproject_lies_on_ray(name: str, dtype: torch.dtype) -> None:
    model, dist = MODELS[name]
    rng = np.random.default_rng(1)
    cameras = random_cameras(model, dist, 5, rng)
    view = torch.from_numpy(rng.integers(0, 5, 2000))
    max_angle = {"pinhole": 0.6, "opencv": 0.55, "fisheye": 1.3}[name]
    points = points_in_front(cameras, view, max_angle, rng).to(dtype)
    px, py, depth = project_points(cameras, view, points)
    assert bool((depth > 0).all())
    if name == "opencv":
        # the distortion really moves the pixels (so the Newton inversion is exercised)
        plain = Cameras.create(cameras.c2w, cameras.fx, cameras.fy, cameras.cx, cameras.cy, 640, 480)
        qx, qy, _ = project_points(plain, view, points)
        assert float(torch.hypot(px - qx, py - qy).max()) > 10.0
    origins, dirs = generate_rays(cameras, view, px, py)
    assert origins.dtype == dtype and dirs.dtype == dtype
    torch.testing.assert_close(torch.linalg.norm(dirs, dim=-1), torch.ones_like(depth))
    rel = (points - origins).to(torch.float64)
    along = (rel * dirs.double()).sum(-1, keepdim=True)
    off_ray = torch.linalg.norm(rel - along * dirs.double(), dim=-1) / depth.double()
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    assert float(off_ray.max()) < tol
    assert bool((along > 0).all())


def test_newton_inversion_converges_to_roundoff() -> None:
    """Undistorting the distorted image of a known direction recovers it to 1e-7 (float64)."""
    rng = np.random.default_rng(2)
    for name in ("opencv", "fisheye"):
        model, dist = MODELS[name]
        cams = random_cameras(model, dist, 1, rng)
        cams.c2w[:] = torch.eye(4)
        n = 500
        d_true = torch.from_numpy(
            np.stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n), -np.ones(n)], -1)
        )
        px, py, _ = project_points(cams, 0, d_true)
        d = pixel_directions_camera(cams, 0, px, py)
        assert float((d - d_true).abs().max()) < 1e-7


@pytest.mark.parametrize("name", ["opencv", "fisheye"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_newton_stops_once_converged_where_all_its_steps_would_end(name, dtype, monkeypatch) -> None:
    """The early stop (`NEWTON_STOP_ULPS`) takes fewer steps than `NEWTON_ITERS` and lands within a
    few units in the last place of where every step would: on a mild lens (a phone's) and on the
    strong wide-angle one above."""
    import ngpkit.cameras.rays as rays_module

    model, strong = MODELS[name]
    mild = [0.058, -0.081, -9.8e-4, 1.6e-4, 0.0, 0.0] if name == "opencv" else [0.01, -0.002, 0.0, 0.0, 0.001, 0.0]
    rng = np.random.default_rng(3)
    px = torch.from_numpy(rng.uniform(0, 640, 4000)).to(dtype)
    py = torch.from_numpy(rng.uniform(0, 480, 4000)).to(dtype)
    inner = "_distort_opencv" if name == "opencv" else "_fisheye_theta_d"
    for dist in (mild, strong):
        cams = random_cameras(model, dist, 1, rng)
        steps = {}
        for label, ulps in (("early", rays_module.NEWTON_STOP_ULPS), ("all", 0)):
            calls = []
            original = getattr(rays_module, inner)
            monkeypatch.setattr(rays_module, inner, lambda *a, _f=original, _c=calls: _c.append(1) or _f(*a))
            monkeypatch.setattr(rays_module, "NEWTON_STOP_ULPS", ulps)
            steps[label] = (pixel_directions_camera(cams, 0, px, py), len(calls))
            monkeypatch.undo()
        (early, n_early), (full, n_full) = steps["early"], steps["all"]
        assert n_early < n_full
        ulp = torch.finfo(dtype).eps * float(full.abs().max())
        assert float((early - full).abs().max()) <= 64 * ulp


def test_mixed_models_in_one_batch() -> None:
    """Views with different models in one batch each use their own model."""
    rng = np.random.default_rng(3)
    parts = [random_cameras(m, d, 2, rng) for m, d in MODELS.values()]
    cameras = Cameras(**{k: torch.cat([getattr(p, k) for p in parts]) for k in Cameras.__dataclass_fields__})
    view = torch.from_numpy(rng.integers(0, len(cameras), 3000))
    points = points_in_front(cameras, view, 0.5, rng).float()
    px, py, depth = project_points(cameras, view, points)
    origins, dirs = generate_rays(cameras, view, px, py)
    rel = points - origins
    along = (rel * dirs).sum(-1, keepdim=True)
    off_ray = torch.linalg.norm(rel - along * dirs, dim=-1) / depth
    assert float(off_ray.max()) < 1e-5
    # one view given as an int (parameters broadcast) equals the same view given per ray
    for v in range(len(cameras)):
        sel = view == v
        o_int, d_int = generate_rays(cameras, v, px[sel], py[sel])
        torch.testing.assert_close(o_int, origins[sel])
        torch.testing.assert_close(d_int, dirs[sel])
        qx, qy, qd = project_points(cameras, v, points[sel])
        torch.testing.assert_close(torch.stack([qx, qy, qd]), torch.stack([px[sel], py[sel], depth[sel]]))


def test_pixel_centre_convention() -> None:
    """With cx = W/2 on an odd-size image the centre pixel (W//2, H//2) looks straight along -z;
    one pixel to the right and down turns by exactly atan(1/f) towards +x and -y."""
    width, height, f = 7, 5, 10.0
    cams = Cameras.create(np.eye(4), f, f, width / 2, height / 2, width, height)
    d = pixel_directions_camera(cams, 0, torch.tensor([3.5, 4.5]), torch.tensor([2.5, 3.5]))
    torch.testing.assert_close(d[0], torch.tensor([0.0, 0.0, -1.0]))
    torch.testing.assert_close(d[1], torch.tensor([1.0 / f, -1.0 / f, -1.0]))
    origins, dirs = all_pixel_rays(cams, 0)
    assert dirs.shape == (height, width, 3) and origins.shape == (height, width, 3)
    torch.testing.assert_close(dirs[2, 3], torch.tensor([0.0, 0.0, -1.0]))
    # corner pixel (0, 0) is up-left: x < 0, y > 0 in OpenGL camera axes
    expected = torch.tensor([-3.0 / f, 2.0 / f, -1.0])
    torch.testing.assert_close(dirs[0, 0], expected / expected.norm())


def test_world_rays_follow_the_pose() -> None:
    """A camera rotated 90 degrees about +y looks along -x (OpenGL: -z rotates to -x)."""
    c2w = np.eye(4)
    c2w[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    cams = Cameras.create(c2w, 50.0, 50.0, 32.0, 32.0, 64, 64)
    o, d = generate_rays(cams, 0, torch.tensor([32.0]), torch.tensor([32.0]))
    torch.testing.assert_close(o[0], torch.tensor([1.0, 2.0, 3.0]))
    torch.testing.assert_close(d[0], torch.tensor([-1.0, 0.0, 0.0]))
    _, d_raw = generate_rays(cams, 0, torch.tensor([42.0]), torch.tensor([32.0]), normalize=False)
    torch.testing.assert_close(d_raw[0], torch.tensor([-1.0, 0.0, -0.2]))


def test_focal_from_fov_closed_form() -> None:
    angle = 0.6911112070083618  # nerf_synthetic lego's camera_angle_x
    assert focal_from_fov(800, angle) == pytest.approx(0.5 * 800 / math.tan(0.5 * angle), rel=1e-12)
    assert focal_from_fov(800, angle) == pytest.approx(1111.1110311937682, rel=1e-9)
    assert focal_from_fov(100, math.pi / 2) == pytest.approx(50.0)
    assert fov_from_focal(800, focal_from_fov(800, angle)) == pytest.approx(angle, rel=1e-12)


def test_ray_aabb_hand_cases() -> None:
    lo, hi = [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]
    origins = torch.tensor(
        [
            [-3.0, 0.0, 0.0],  # along +x through the centre: enters at 2, leaves at 4
            [0.0, 0.0, 5.0],  # along -z: 4 .. 6
            [0.0, 3.0, 0.0],  # along +x, outside in y: misses (zero components, no NaN)
            [0.2, 0.3, -0.1],  # inside, along +y: 0 .. 0.7
            [3.0, 0.0, 0.0],  # box behind the origin: misses
            [-3.0, -3.0, 0.0],  # diagonal in xy through the centre
            [-3.0, 1.0, 0.0],  # exactly on the y = 1 slab plane, along +x: enters 2 .. 4
            [0.0, 0.0, 0.0],  # zero direction: no ray
        ]
    )
    dirs = torch.tensor(
        [
            [1.0, 0.0, 0.0],
            [0.0, 0.0, -1.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ]
    )
    t_near, t_far, hit = ray_aabb(origins, dirs, lo, hi)
    assert not torch.isnan(t_near).any() and not torch.isnan(t_far).any()
    assert hit.tolist() == [True, True, False, True, False, True, True, False]
    torch.testing.assert_close(t_near[[0, 1, 3, 5, 6]], torch.tensor([2.0, 4.0, 0.0, 2.0, 2.0]))
    torch.testing.assert_close(t_far[[0, 1, 3, 5, 6]], torch.tensor([4.0, 6.0, 0.7, 4.0, 4.0]))
    assert t_near[~hit].eq(0).all() and t_far[~hit].eq(0).all()


def test_ray_aabb_matches_point_membership() -> None:
    """Random rays: midpoints of [t_near, t_far] are inside the box, the entry/exit points are on
    its surface, and a ray reported as a miss has no sampled point inside."""
    g = torch.Generator().manual_seed(0)
    o = torch.rand(4000, 3, generator=g, dtype=torch.float64) * 6 - 3
    # aim at points around the box so that both hits and misses are common
    d = torch.rand(4000, 3, generator=g, dtype=torch.float64) * 3 - 1.5 - o
    d[::7, 1] = 0.0  # include zero components
    lo = torch.tensor([-1.0, -0.5, -0.25], dtype=torch.float64)
    hi = torch.tensor([1.0, 0.5, 0.75], dtype=torch.float64)
    t0, t1, hit = ray_aabb(o, d, lo, hi)
    mid = o + 0.5 * (t0 + t1)[:, None] * d
    assert bool(((mid >= lo) & (mid <= hi)).all(-1)[hit].all())
    far = o + t1[:, None] * d
    on_face = ((far - lo).abs().amin(-1) < 1e-9) | ((far - hi).abs().amin(-1) < 1e-9)
    assert bool(on_face[hit].all())
    ts = torch.linspace(0, 10, 2001, dtype=torch.float64)
    pts = o[:, None, :] + ts[None, :, None] * d[:, None, :]
    inside_any = ((pts > lo) & (pts < hi)).all(-1).any(-1)
    assert not bool(inside_any[~hit].any())
    assert int(hit.sum()) > 200 and int((~hit).sum()) > 200


def test_ndc_maps_ray_points_to_projected_points() -> None:
    """A world point o + t d maps to NDC (-f/(W/2) x/z, -f/(H/2) y/z, 1 + 2n/z), and it lies on the
    NDC ray at t' = 1 - o_z/p_z (o the origin moved to the near plane), with t' = 0 at the near
    plane and t' -> 1 at infinity."""
    g = torch.Generator().manual_seed(1)
    n_rays, H, W, focal, near = 500, 378, 504, 407.0, 1.0
    o = torch.randn(n_rays, 3, generator=g, dtype=torch.float64) * 0.1
    d = torch.randn(n_rays, 3, generator=g, dtype=torch.float64) * 0.3
    d[:, 2] = -1.0
    o_ndc, d_ndc = ndc_rays(o, d, H, W, focal, near)
    torch.testing.assert_close(o_ndc[:, 2], torch.full((n_rays,), -1.0, dtype=torch.float64))
    t_n = -(near + o[:, 2]) / d[:, 2]
    o_near = o + t_n[:, None] * d
    for t in (0.5, 2.0, 10.0, 1000.0):
        p = o + (t_n + t)[:, None] * d
        proj = torch.stack(
            [-focal / (W / 2) * p[:, 0] / p[:, 2], -focal / (H / 2) * p[:, 1] / p[:, 2], 1 + 2 * near / p[:, 2]], -1
        )
        t_prime = 1 - o_near[:, 2] / p[:, 2]
        torch.testing.assert_close(o_ndc + t_prime[:, None] * d_ndc, proj)
        assert bool(((t_prime > 0) & (t_prime < 1)).all())
    torch.testing.assert_close((o_ndc + d_ndc)[:, 2], torch.ones(n_rays, dtype=torch.float64))
