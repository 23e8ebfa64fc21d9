"""SDF fitting (Instant-NGP §5.2): learn the signed distance of a mesh with a 3D hash-grid field.

The mesh is normalised into [0, 1]^3 (centred, longest side 1 − 2·margin; `MeshNormalization`
is stored with the run). Every step draws `batch` training points: `uniform_fraction` of them
uniform in the cube, the rest area-uniform surface samples perturbed by isotropic Gaussians with
the standard deviations `near_sigmas` (in equal shares; the paper trains mostly near the surface),
takes their exact signed distance from `MeshSDF` (fresh every step), and minimises the paper's
MAPE loss |pred − gt| / (|gt| + 0.01).

Metrics (all in normalised-cube units): IoU of the inside sets (sdf < 0) of field and ground truth
on fixed uniform points (`iou`) and on fixed near-surface points (σ = eval_sigma,
`iou_near_surface`); the mean absolute error near the surface (`mae_near_surface`).
`mesh_metrics` adds the symmetric Chamfer distance of a marching-cubes mesh of the field
(mean point-to-mesh distance pred → GT plus GT → pred, over area-uniform samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ngpkit.fields.sdf import SdfField
from ngpkit.mesh_sdf import MeshNormalization, MeshSDF
from ngpkit.ops.mlp import resolve_precision
from ngpkit.tasks.image import budget_decay
from ngpkit.train import StepOutput


@dataclass
class SdfConfig:
    """Model and sampling settings of an SDF fit (saved in the run's config.json)."""

    mesh: str = ""
    margin: float = 0.05
    sign: str = "auto"  # ground-truth sign: auto | pseudonormal | winding (see ngpkit.ops.mesh_sdf)
    n_levels: int = 16
    n_features: int = 2
    log2_T: int = 19
    n_min: int = 16
    n_max: int = 2048
    hidden: int = 64
    n_hidden: int = 2
    batch: int = 1 << 16
    uniform_fraction: float = 0.125
    near_sigmas: tuple[float, ...] = (0.01, 0.001)
    mape_eps: float = 0.01
    precision: str = "auto"
    decay_start: float = 0.5
    decay_final: float = 0.1
    eval_points: int = 1 << 18
    eval_sigma: float = 0.01
    eval_seed: int = 12345
    chunk: int = 1 << 18


def make_field(config: SdfConfig) -> SdfField:
    return SdfField(config.n_levels, config.n_features, config.log2_T, config.n_min, config.n_max,
                    config.hidden, config.n_hidden, resolve_precision(config.precision))


def sample_training_points(gt: MeshSDF, n: int, uniform_fraction: float, sigmas: tuple[float, ...],
                           generator: torch.Generator) -> torch.Tensor:
    """n points in [0, 1]^3: uniform ones, then surface samples + N(0, σ²) for each σ in turn."""
    n_uniform = int(round(n * uniform_fraction)) if sigmas else n
    parts = [torch.rand(n_uniform, 3, generator=generator)]
    n_near = n - n_uniform
    for k, sigma in enumerate(sigmas):
        m = n_near // len(sigmas) + (1 if k < n_near % len(sigmas) else 0)
        surface = gt.sample_surface(m, generator)
        parts.append(surface + sigma * torch.randn(m, 3, generator=generator))
    return torch.cat(parts).clamp_(0.0, 1.0)


def iou(pred_inside: torch.Tensor, gt_inside: torch.Tensor) -> float:
    union = int((pred_inside | gt_inside).sum())
    return 1.0 if union == 0 else int((pred_inside & gt_inside).sum()) / union


class SdfTask:
    """Task protocol implementation for the generic Trainer."""

    def __init__(self, config: SdfConfig, gt: MeshSDF | None = None, normalization: MeshNormalization | None = None,
                 device: str | torch.device = "cpu"):
        self.config = config
        if gt is None:
            gt, normalization = MeshSDF.from_file(config.mesh, config.margin, config.sign)
        self.gt = gt
        self.normalization = normalization
        self.device = torch.device(device)
        self.field = make_field(config).to(self.device)
        g = torch.Generator().manual_seed(config.eval_seed)
        self.eval_uniform = torch.rand(config.eval_points, 3, generator=g)
        self.eval_near = (gt.sample_surface(config.eval_points, g)
                          + config.eval_sigma * torch.randn(config.eval_points, 3, generator=g)).clamp_(0, 1)
        self.eval_uniform_gt = gt(self.eval_uniform)
        self.eval_near_gt = gt(self.eval_near)

    # --- Task protocol -------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        return [{"params": list(self.field.encoding.parameters())}, {"params": list(self.field.mlp.parameters())}]

    def lr_factor(self, step: int, progress: float) -> float:
        return budget_decay(progress, self.config.decay_start, self.config.decay_final)

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        c = self.config
        pts = sample_training_points(self.gt, c.batch, c.uniform_fraction, tuple(c.near_sigmas), generator)
        target = self.gt(pts).to(self.device)
        pred = self.field(pts.to(self.device))
        loss = torch.mean(torch.abs(pred - target) / (target.abs() + c.mape_eps))
        return StepOutput(loss=loss, log={}, rays=pts.shape[0], samples=pts.shape[0])

    def after_step(self, step: int, generator: torch.Generator) -> None:
        return None

    @torch.no_grad()
    def validate(self, step: int, out_dir: Path | None) -> dict[str, float]:
        pred_u = self.predict(self.eval_uniform)
        pred_n = self.predict(self.eval_near)
        return {
            "iou": iou(pred_u < 0, self.eval_uniform_gt < 0),
            "iou_near_surface": iou(pred_n < 0, self.eval_near_gt < 0),
            "mae_near_surface": float((pred_n - self.eval_near_gt).abs().mean()),
        }

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])

    def predict(self, points: torch.Tensor) -> torch.Tensor:
        return predict(self.field, points, self.config.chunk)


@torch.no_grad()
def predict(field: SdfField, points: torch.Tensor, chunk: int = 1 << 18) -> torch.Tensor:
    """Field values at points (N, 3), in chunks, on the CPU."""
    device = next(field.parameters()).device
    out = [field(p.to(device)).cpu() for p in points.split(chunk)]
    return torch.cat(out) if out else torch.zeros(0)


# --- meshes and metrics ---------------------------------------------------------------------


def field_mesh(field: SdfField, resolution: int = 256, chunk: int = 1 << 18):
    """Marching-cubes mesh (unit-cube coordinates) of the field's zero level set; the grid is
    padded with outside values, so the surface is closed even where it meets the cube."""
    from ngpkit.export.marching import extract_mesh

    return extract_mesh(lambda p: predict(field, p, chunk), resolution, pad_value=1.0)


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
    from ngpkit.ops.mesh_sdf import signed_distance

    d_pg = signed_distance(pred_pts, gt.prepared, "unsigned")[0]
    d_gp = signed_distance(gt_pts, pred.prepared, "unsigned")[0]
    return float(d_pg.mean() + d_gp.mean())


# --- sphere tracing ---------------------------------------------------------------------------


@torch.no_grad()
def sphere_trace(sdf, origins: torch.Tensor, dirs: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor,
                 active: torch.Tensor, iterations: int = 128, eps: float = 2e-4,
                 step_scale: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
    """March each active ray by the field value until |sdf| < eps (hit) or t > t_far (miss).
    `step_scale` < 1 guards against a learned field that overestimates distances. Returns t, hit."""
    t = t_near.clone()
    hit = torch.zeros_like(active)
    idx = active.nonzero()[:, 0]
    for _ in range(iterations):
        if idx.numel() == 0:
            break
        d = sdf(origins[idx] + t[idx, None] * dirs[idx])
        close = d.abs() < eps
        hit[idx[close]] = True
        t[idx] = t[idx] + torch.where(close, torch.zeros_like(d), d * step_scale)
        alive = ~close & (t[idx] <= t_far[idx])
        idx = idx[alive]
    return t, hit


def orbit_camera(resolution: int, azimuth: float, elevation: float, distance: float = 2.0, fov_deg: float = 35.0,
                 up: tuple[float, float, float] = (0.0, 1.0, 0.0)):
    """A pinhole camera looking at the cube centre from (azimuth, elevation) degrees about `up`."""
    from ngpkit.data.scene import Cameras
    from ngpkit.export.camera_path import look_at

    up_v = np.asarray(up, dtype=np.float64)
    up_v = up_v / np.linalg.norm(up_v)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up_v[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(up_v, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up_v, e1)
    az, el = math.radians(azimuth), math.radians(elevation)
    direction = math.cos(el) * (math.cos(az) * e2 + math.sin(az) * e1) + math.sin(el) * up_v
    centre = np.full(3, 0.5)
    c2w = look_at(centre + distance * direction, centre, up_v)
    focal = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    return Cameras.create(c2w, focal, focal, resolution / 2, resolution / 2, resolution, resolution)


@torch.no_grad()
def render_normals(field: SdfField, resolution: int = 512, azimuth: float = 30.0, elevation: float = 20.0,
                   up: tuple[float, float, float] = (0.0, 1.0, 0.0), chunk: int = 1 << 16) -> np.ndarray:
    """Sphere-traced image of the zero level set, coloured by the normal (0.5 + 0.5 n) and shaded
    by a light at the camera; white background. uint8 (R, R, 3)."""
    from ngpkit.cameras import all_pixel_rays, ray_aabb

    cameras = orbit_camera(resolution, azimuth, elevation, up=up)
    origins, dirs = all_pixel_rays(cameras, 0)
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    t_near, t_far, inside_box = ray_aabb(origins, dirs, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    image = torch.ones(origins.shape[0], 3)
    device = next(field.parameters()).device

    def sdf(p: torch.Tensor) -> torch.Tensor:
        return field(p.to(device)).cpu()

    for s in range(0, origins.shape[0], chunk):
        sl = slice(s, s + chunk)
        t, hit = sphere_trace(sdf, origins[sl], dirs[sl], t_near[sl], t_far[sl], inside_box[sl])
        if not bool(hit.any()):
            continue
        rows = hit.nonzero()[:, 0]
        x = origins[sl][rows] + t[rows, None] * dirs[sl][rows]
        n = field.normals(x.to(device)).cpu()
        light = (0.8 * -dirs[sl][rows] + 0.2 * torch.tensor(up, dtype=torch.float32)).nan_to_num()
        light = light / light.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        shade = 0.35 + 0.65 * (n * light).sum(-1).clamp_min(0)[:, None]
        image[s + rows] = ((0.5 + 0.5 * n) * shade).clamp(0, 1)
    return (image.reshape(resolution, resolution, 3).numpy() * 255 + 0.5).astype(np.uint8)
