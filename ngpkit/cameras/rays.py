"""Rays from cameras: pixel -> camera-space direction (with lens undistortion), world rays,
the forward projection, ray/box intersection and the NeRF NDC warp.

Conventions (docs/design.md, "Frames and conventions"): poses are camera-to-world in OpenGL axes (x right, y up, the
camera looks along -z). Pixel (i, j) has its centre at px = i + 0.5, py = j + 0.5. Intrinsics
and distortion follow OpenCV: normalized image coordinates are ((px - cx)/fx, (py - cy)/fy) with
y pointing down, so the OpenGL camera direction of an undistorted point (x_u, y_u) is
(x_u, -y_u, -1).

Everything is batched over rays, runs on any device, and works in the dtype of the pixel
coordinates (float32 or float64); nothing here needs gradients.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ngpkit.cameras.types import OPENCV, OPENCV_FISHEYE, PINHOLE, Cameras

NEWTON_ITERS = 10  # quadratic convergence: 10 steps reach float32/float64 round-off from the distorted guess
# Newton stops early once no update exceeds this many units in the last place of 1 (or of the
# largest coordinate): the rays have converged, and further steps only move some of them back
# and forth by one ulp (on the fox's lens, after 3 steps, 2 % of the rays do so for ever).
NEWTON_STOP_ULPS = 4


def _converged(update: torch.Tensor, values: torch.Tensor) -> bool:
    """Whether the largest Newton step is within `NEWTON_STOP_ULPS` of round-off."""
    if update.numel() == 0:
        return True
    scale = max(1.0, float(values.abs().max()))
    return float(update.abs().max()) <= NEWTON_STOP_ULPS * torch.finfo(values.dtype).eps * scale


def focal_from_fov(width: float, angle: float) -> float:
    """Focal length in pixels of an image `width` pixels wide whose horizontal field of view is
    `angle` radians (Blender's camera_angle_x): f = 0.5 W / tan(0.5 angle)."""
    return 0.5 * float(width) / math.tan(0.5 * float(angle))


def fov_from_focal(width: float, focal: float) -> float:
    """Inverse of `focal_from_fov`: the field of view in radians."""
    return 2.0 * math.atan(0.5 * float(width) / float(focal))


def _view_index(view, cameras: Cameras) -> torch.Tensor:
    """View indices as an int64 tensor on the cameras' device: 0-dim for a single view (its
    parameters then broadcast over all rays instead of being copied per ray), else per ray."""
    return torch.as_tensor(view, dtype=torch.int64, device=cameras.c2w.device)


def _gather(values: torch.Tensor, view: torch.Tensor, device, dtype) -> torch.Tensor:
    return values[view].to(device=device, dtype=dtype)


def _models_present(cameras: Cameras) -> set[int]:
    return set(int(m) for m in torch.unique(cameras.model).tolist())


# --- OpenCV radial-tangential model ---------------------------------------------------------


def _distort_opencv(x, y, k1, k2, p1, p2, k3):
    """Distorted normalized coordinates of undistorted (x, y): returns xd, yd and the Jacobian
    entries (dxd/dx, dxd/dy, dyd/dx, dyd/dy)."""
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    xy = x * y
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
    j00 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    j01 = 2.0 * xy * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    j10 = j01  # the model's Jacobian is symmetric
    j11 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, j00, j01, j10, j11


def _undistort_opencv(xd, yd, k1, k2, p1, p2, k3):
    """Invert the radial-tangential model by Newton's method on the 2x2 system, starting from the
    distorted point, for at most `NEWTON_ITERS` steps and until they converge (`_converged`); a
    singular Jacobian (far outside the lens's valid domain) stops that ray."""
    x, y = xd.clone(), yd.clone()
    for _ in range(NEWTON_ITERS):
        fx_, fy_, j00, j01, j10, j11 = _distort_opencv(x, y, k1, k2, p1, p2, k3)
        rx, ry = fx_ - xd, fy_ - yd
        det = j00 * j11 - j01 * j10
        ok = det.abs() > 1e-12
        safe = torch.where(ok, det, torch.ones_like(det))
        dx = torch.where(ok, (j11 * rx - j01 * ry) / safe, torch.zeros_like(det))
        dy = torch.where(ok, (j00 * ry - j10 * rx) / safe, torch.zeros_like(det))
        x, y = x - dx, y - dy
        if _converged(torch.maximum(dx.abs(), dy.abs()), torch.maximum(x.abs(), y.abs())):
            break
    return x, y


# --- OpenCV fisheye (equidistant) model -----------------------------------------------------


def _fisheye_theta_d(theta, k1, k2, k3, k4):
    t2 = theta * theta
    return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _undistort_fisheye_theta(theta_d, k1, k2, k3, k4):
    """Angle from the optical axis whose distorted radius is theta_d, by Newton on
    theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8) = theta_d, kept in [0, pi], until it
    converges (`_converged`)."""
    theta = theta_d.clone()
    for _ in range(NEWTON_ITERS):
        t2 = theta * theta
        f = _fisheye_theta_d(theta, k1, k2, k3, k4) - theta_d
        df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
        ok = df.abs() > 1e-12
        step = torch.where(ok, f / torch.where(ok, df, torch.ones_like(df)), torch.zeros_like(df))
        moved = (theta - step).clamp(0.0, math.pi)
        theta, update = moved, moved - theta
        if _converged(update, theta):
            break
    return theta


# --- pixels <-> camera directions -----------------------------------------------------------


def pixel_directions_camera(cameras: Cameras, view, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Camera-space (OpenGL) directions [R, 3] of the pixel positions px, py [R] in views `view`
    (an int or an int tensor [R]), undistorted per each view's model.

    PINHOLE and OPENCV give (x_u, -y_u, -1), so a ray parameter along the unnormalized direction
    is z-depth. OPENCV_FISHEYE gives the same form for angles below 90 degrees from the axis and
    the unit vector (sin t u, -cos t) beyond (a fisheye can see past 180 degrees).
    """
    dtype = px.dtype if px.dtype.is_floating_point else torch.float32
    px, py = px.to(dtype), py.to(dtype)
    device = px.device
    view = _view_index(view, cameras)
    fx = _gather(cameras.fx, view, device, dtype)
    fy = _gather(cameras.fy, view, device, dtype)
    cx = _gather(cameras.cx, view, device, dtype)
    cy = _gather(cameras.cy, view, device, dtype)
    xd = (px - cx) / fx
    yd = (py - cy) / fy
    dirs = torch.stack([xd, -yd, -torch.ones_like(xd)], dim=-1)
    present = _models_present(cameras)
    if present <= {PINHOLE}:
        return dirs
    model = cameras.model[view].to(device)
    dist = _gather(cameras.dist, view, device, dtype)
    k1, k2, p1, p2, k3, k4 = dist.unbind(-1)
    if OPENCV in present:
        xu, yu = _undistort_opencv(xd, yd, k1, k2, p1, p2, k3)
        d_cv = torch.stack([xu, -yu, -torch.ones_like(xu)], dim=-1)
        dirs = torch.where((model == OPENCV)[..., None], d_cv, dirs)
    if OPENCV_FISHEYE in present:
        # Cameras.dist keeps k1 k2 p1 p2 k3 k4; the fisheye model uses k1 k2 k3 k4 (p1 p2 unused).
        theta_d = torch.sqrt(xd * xd + yd * yd)
        theta = _undistort_fisheye_theta(theta_d, k1, k2, k3, k4)
        has_r = theta_d > 1e-12
        inv_r = torch.where(has_r, 1.0 / torch.where(has_r, theta_d, torch.ones_like(theta_d)), torch.zeros_like(theta_d))
        ux, uy = xd * inv_r, yd * inv_r  # unit direction in the image plane (OpenCV axes)
        front = theta < (0.5 * math.pi - 1e-6)
        tan_t = torch.tan(torch.where(front, theta, torch.zeros_like(theta)))
        sin_t, cos_t = torch.sin(theta), torch.cos(theta)
        d_front = torch.stack([tan_t * ux, -tan_t * uy, -torch.ones_like(theta)], dim=-1)
        d_back = torch.stack([sin_t * ux, -sin_t * uy, -cos_t], dim=-1)
        d_fe = torch.where(front[..., None], d_front, d_back)
        dirs = torch.where((model == OPENCV_FISHEYE)[..., None], d_fe, dirs)
    return dirs


def generate_rays(
    cameras: Cameras, view, px: torch.Tensor, py: torch.Tensor, normalize: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space rays through pixel positions px, py [R] of views `view`: origins [R, 3] (the
    camera centres) and directions [R, 3] = R_c2w @ d_cam, unit length when `normalize` (else
    the camera-space z component is -1, so the ray parameter is z-depth)."""
    d_cam = pixel_directions_camera(cameras, view, px, py)
    view = _view_index(view, cameras)
    c2w = _gather(cameras.c2w, view, d_cam.device, d_cam.dtype)
    dirs = (c2w[..., :3, :3] @ d_cam[..., None])[..., 0]
    if normalize:
        dirs = dirs / torch.linalg.norm(dirs, dim=-1, keepdim=True)
    origins = c2w[..., :3, 3].expand_as(dirs).contiguous()
    return origins, dirs


def image_pixels(width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates (column + 0.5, row + 0.5) of a whole image, row-major, each [H W]."""
    j, i = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    return i.reshape(-1).float() + 0.5, j.reshape(-1).float() + 0.5


def all_pixel_rays(
    cameras: Cameras, view_index: int, normalize: bool = True, device: torch.device | str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through every pixel centre of one view: origins and directions, each [H, W, 3]."""
    device = cameras.c2w.device if device is None else torch.device(device)
    width, height = int(cameras.width[view_index]), int(cameras.height[view_index])
    xs = torch.arange(width, dtype=torch.float32, device=device) + 0.5
    ys = torch.arange(height, dtype=torch.float32, device=device) + 0.5
    py, px = torch.meshgrid(ys, xs, indexing="ij")
    return generate_rays(cameras, int(view_index), px, py, normalize=normalize)


def project_points(cameras: Cameras, view, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward camera model: pixel positions px, py and z-depth (distance along the viewing axis,
    negative behind the camera) of world points [R, 3] in views `view`, with lens distortion.
    The inverse of `generate_rays` for points in front of the camera."""
    dtype = points_world.dtype
    device = points_world.device
    view = _view_index(view, cameras)
    centre = _gather(cameras.c2w[:, :3, 3], view, device, dtype)
    # The exact inverse rather than R^T: stored float32 rotations are orthonormal only to ~1e-7,
    # and this keeps projection the inverse of generate_rays to round-off.
    w2c_rot = torch.linalg.inv(cameras.c2w[:, :3, :3].double())
    w2c_rot = _gather(w2c_rot, view, device, dtype)
    p_cam = (w2c_rot @ (points_world - centre)[..., None])[..., 0]
    a, b, depth = p_cam[..., 0], -p_cam[..., 1], -p_cam[..., 2]  # OpenCV axes
    x, y = a / depth, b / depth
    fx = _gather(cameras.fx, view, device, dtype)
    fy = _gather(cameras.fy, view, device, dtype)
    cx = _gather(cameras.cx, view, device, dtype)
    cy = _gather(cameras.cy, view, device, dtype)
    present = _models_present(cameras)
    if not present <= {PINHOLE}:
        model = cameras.model[view].to(device)
        k1, k2, p1, p2, k3, k4 = _gather(cameras.dist, view, device, dtype).unbind(-1)
        if OPENCV in present:
            xo, yo, *_ = _distort_opencv(x, y, k1, k2, p1, p2, k3)
            is_cv = model == OPENCV
            x, y = torch.where(is_cv, xo, x), torch.where(is_cv, yo, y)
        if OPENCV_FISHEYE in present:
            r = torch.sqrt(a * a + b * b)
            theta = torch.atan2(r, depth)
            theta_d = _fisheye_theta_d(theta, k1, k2, k3, k4)
            has_r = r > 0
            scale = torch.where(has_r, theta_d / torch.where(has_r, r, torch.ones_like(r)), torch.zeros_like(r))
            is_fe = model == OPENCV_FISHEYE
            x, y = torch.where(is_fe, a * scale, x), torch.where(is_fe, b * scale, y)
    return fx * x + cx, fy * y + cy, depth


def frustum_box(cameras: Cameras, near, far) -> np.ndarray:
    """(2, 3) box around every camera's centre and its pinhole frustum between z-depths near[i]
    and far[i] (lens distortion ignored)."""
    c2w = cameras.c2w.double().numpy()
    near, far = np.broadcast_to(np.asarray(near, np.float64), len(c2w)), np.broadcast_to(np.asarray(far, np.float64), len(c2w))
    points = [c2w[:, :3, 3]]
    for i in range(len(c2w)):
        w, h = float(cameras.width[i]), float(cameras.height[i])
        fx, fy, cx, cy = (float(v[i]) for v in (cameras.fx, cameras.fy, cameras.cx, cameras.cy))
        u, v = np.array([0.0, w, 0.0, w]), np.array([0.0, 0.0, h, h])
        d = np.stack([(u - cx) / fx, -(v - cy) / fy, -np.ones(4)], axis=1) @ c2w[i, :3, :3].T  # z-depth 1
        points += [c2w[i, :3, 3] + depth * d for depth in (near[i], far[i])]
    pts = np.concatenate(points)
    return np.stack([pts.min(axis=0), pts.max(axis=0)])


# --- ray / box and NDC ----------------------------------------------------------------------


def ray_aabb(
    origins: torch.Tensor, dirs: torch.Tensor, aabb_min, aabb_max
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab-method intersection of rays [R, 3] with the box [aabb_min, aabb_max].

    Returns t_near (clamped at 0, so an origin inside the box gives 0), t_far and hit_mask [R].
    A zero direction component never divides: that slab is all-or-nothing depending on whether
    the origin lies within it. Missed rays (including a box wholly behind the origin, a ray
    that only grazes an edge, and a zero direction) get t_near = t_far = 0.
    """
    lo = torch.as_tensor(aabb_min, dtype=origins.dtype, device=origins.device)
    hi = torch.as_tensor(aabb_max, dtype=origins.dtype, device=origins.device)
    zero = dirs == 0
    safe = torch.where(zero, torch.ones_like(dirs), dirs)
    t1, t2 = (lo - origins) / safe, (hi - origins) / safe
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(dirs, math.inf)
    t_lo = torch.where(zero, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
    t_hi = torch.where(zero, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
    t_near = t_lo.amax(dim=-1).clamp_min(0.0)
    t_far = t_hi.amin(dim=-1)
    hit = (t_far > t_near) & ~zero.all(dim=-1)
    zeros = torch.zeros_like(t_near)
    return torch.where(hit, t_near, zeros), torch.where(hit, t_far, zeros), hit


def ndc_rays(
    origins: torch.Tensor, dirs: torch.Tensor, H: int, W: int, focal: float, near: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """NeRF's normalized device coordinates for forward-facing scenes (Mildenhall et al. 2020,
    appendix C). Rays must be in a frame where the cameras look roughly along -z (LLFF poses
    after recentring). Each origin is first moved along its ray to the near plane z = -near,
    o <- o + t_n d with t_n = -(near + o_z) / d_z; then

        o' = (-f/(W/2) o_x/o_z,  -f/(H/2) o_y/o_z,  1 + 2 near/o_z)
        d' = (-f/(W/2) (d_x/d_z - o_x/o_z),  -f/(H/2) (d_y/d_z - o_y/o_z),  -2 near/o_z)

    so that the world segment from the near plane to infinity maps to t' in [0, 1) and
    z' from -1 to 1. The directions d' are not unit length (they must not be normalized).
    """
    t_n = -(near + origins[..., 2]) / dirs[..., 2]
    o = origins + t_n[..., None] * dirs
    ox, oy, oz = o.unbind(-1)
    dx, dy, dz = dirs.unbind(-1)
    ax, ay = -focal / (0.5 * W), -focal / (0.5 * H)
    o_ndc = torch.stack([ax * ox / oz, ay * oy / oz, 1.0 + 2.0 * near / oz], dim=-1)
    d_ndc = torch.stack([ax * (dx / dz - ox / oz), ay * (dy / dz - oy / oz), -2.0 * near / oz], dim=-1)
    return o_ndc, d_ndc


def ndc_to_distance(t_ndc: torch.Tensor, origins: torch.Tensor, dirs: torch.Tensor, near: float = 1.0) -> torch.Tensor:
    """Distance along the world ray (origins, dirs; |dirs| need not be 1) from its origin to the
    point at NDC ray parameter t' (`ndc_rays`). With o shifted to the near plane by t_n, the NDC
    point at t' is o + t d with t = o_z t' / ((1 - t') d_z); t' -> 1 is infinitely far (clamped
    at 1 - 1e-6)."""
    t_n = -(near + origins[..., 2]) / dirs[..., 2]
    oz = origins[..., 2] + t_n * dirs[..., 2]
    t = t_ndc.clamp(max=1.0 - 1e-6)
    t_world = t_n + oz * t / ((1.0 - t) * dirs[..., 2])
    return t_world * torch.linalg.vector_norm(dirs, dim=-1)
