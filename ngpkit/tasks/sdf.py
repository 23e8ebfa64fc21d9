"""SDF fitting (Instant-NGP §5.2): learn the signed distance of a mesh with a 3D hash-grid field.

The mesh is normalised into [0, 1]^3 (centred, longest side 1 − 2·margin; the `MeshNormalization`
is stored with the run). Every step draws `batch` training points: `uniform_fraction` of them
uniform in the cube, the rest area-uniform surface samples perturbed by isotropic Gaussians with
the standard deviations `near_sigmas` (in equal shares; the paper trains mostly near the surface),
takes their exact signed distance from `MeshSDF` (fresh every step), and minimises the paper's
MAPE loss |pred − gt| / (|gt| + 0.01).

Metrics (all in normalised-cube units): IoU of the inside sets (sdf < 0) of field and ground truth
on fixed uniform points (`iou`) and on fixed near-surface points (σ = eval.sigma,
`iou_near_surface`); the mean absolute error near the surface (`mae_near_surface`). After the
fit, `finish` writes the marching-cubes mesh (RUN/mesh.ply, in the input mesh's coordinates) and
adds its symmetric Chamfer distance, watertightness and piece count.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
import torch

from ngpkit.cameras import OrbitBasis, all_pixel_rays, ray_aabb
from ngpkit.cameras.paths import pinhole_cameras
from ngpkit.errors import NgpError
from ngpkit.fields.sdf import SdfField
from ngpkit.meshes.compare import chamfer_distance, mesh_report
from ngpkit.meshes.marching import extract_mesh, write_mesh
from ngpkit.meshes.sdf import MeshNormalization, MeshSDF
from ngpkit.ops.mlp import resolve_precision
from ngpkit.render.sphere_trace import sphere_trace
from ngpkit.tasks.config import FitOptim, Loop, alias, budget_decay
from ngpkit.tasks.protocol import StepOutput
from ngpkit.tasks.validation import N_MIN_AT_MOST_N_MAX, SEED_LIMIT, Relation, at_least, between, fraction, positive


@dataclass
class MeshData:
    """The mesh to fit."""

    path: str = ""
    """Triangle mesh file (OBJ, PLY, STL, OFF, GLB)."""
    margin: Annotated[float, between(0, 0.5, open_high=True)] = 0.05
    """Space left on each side of the normalised cube."""
    sign: Literal["auto", "pseudonormal", "winding"] = "auto"
    """Ground-truth sign: pseudonormal, winding number, or auto (winding number near open edges)."""


@dataclass
class GridModel:
    """A hash grid and a bias-free ReLU MLP."""

    n_levels: Annotated[int, between(1, 64)] = 16
    """Hash-grid levels L."""
    n_features: Annotated[int, between(1, 64)] = 2
    """Features per level F."""
    log2_T: Annotated[int, alias("--log2-T"), between(1, 30)] = 19
    """Hash-table size per level, 2^T entries (14..24)."""
    n_min: Annotated[int, at_least(1)] = 16
    """Coarsest grid resolution."""
    n_max: Annotated[int, at_least(1)] = 2048
    """Finest grid resolution."""
    hidden: Annotated[int, at_least(1)] = 64
    """Width of the hidden layers."""
    n_hidden: Annotated[int, at_least(0)] = 2
    """Hidden layers."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """MLP matrix products; auto: bf16 where the CPU has AMX, else fp32."""
    relations: ClassVar[tuple[Relation, ...]] = (N_MIN_AT_MOST_N_MAX,)


@dataclass
class SdfSamplerConfig:
    """Training points per step."""

    batch: Annotated[int, at_least(1)] = 1 << 16
    """Points per step."""
    uniform_fraction: Annotated[float, fraction()] = 0.125
    """Share of points uniform in the cube; the rest lie near the surface."""
    near_sigmas: Annotated[tuple[float, ...], positive(each=True, min_len=1)] = (0.01, 0.001)
    """Standard deviations of the near-surface perturbations (equal shares)."""
    mape_eps: Annotated[float, positive()] = 0.01
    """MAPE loss |pred - gt| / (|gt| + eps)."""


@dataclass
class SdfEval:
    """Validation points and the mesh written after the fit."""

    points: Annotated[int, at_least(1)] = 1 << 18
    """Points per validation set (uniform, near surface)."""
    sigma: Annotated[float, positive()] = 0.01
    """Spread of the near-surface validation points."""
    seed: Annotated[int, between(0, SEED_LIMIT - 1)] = 12345
    """Seed of the validation points."""
    chunk: Annotated[int, at_least(1)] = 1 << 18
    """Points per field evaluation."""
    mesh_resolution: Annotated[int, at_least(2, also=(0,), meaning="no mesh")] = 256
    """Marching-cubes grid of RUN/mesh.ply after the fit (0: none)."""


@dataclass
class SdfConfig:
    """Signed-distance fitting of a mesh (Instant-NGP §5.2)."""

    data: MeshData = field(default_factory=MeshData)
    model: GridModel = field(default_factory=GridModel)
    sampler: SdfSamplerConfig = field(default_factory=SdfSamplerConfig)
    optim: FitOptim = field(default_factory=FitOptim)
    eval: SdfEval = field(default_factory=SdfEval)
    loop: Loop = field(default_factory=lambda: Loop(steps=10000, val_every=0, val_minutes=0.5, checkpoint_every=0))


def make_field(config: SdfConfig) -> SdfField:
    m = config.model
    return SdfField(m.n_levels, m.n_features, m.log2_T, m.n_min, m.n_max, m.hidden, m.n_hidden,
                    resolve_precision(m.precision))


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


def validation_points(gt: MeshSDF, n: int, sigma: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed uniform and near-surface point sets (in [0, 1]^3) for IoU."""
    g = torch.Generator().manual_seed(seed)
    uniform = torch.rand(n, 3, generator=g)
    near = (gt.sample_surface(n, g) + sigma * torch.randn(n, 3, generator=g)).clamp_(0, 1)
    return uniform, near


class SdfTask:
    """An SDF fit; `gt` may be None for a run reopened to mesh or render without its mesh file."""

    def __init__(self, config: SdfConfig, gt: MeshSDF | None, normalization: MeshNormalization,
                 device: str | torch.device = "cpu"):
        self.config = config
        self.gt = gt
        self.normalization = normalization
        self.device = torch.device(device)
        self.field = make_field(config).to(self.device)
        if gt is not None:
            self.eval_uniform, self.eval_near = validation_points(gt, config.eval.points, config.eval.sigma,
                                                                  config.eval.seed)
            self.eval_uniform_gt, self.eval_near_gt = gt(self.eval_uniform), gt(self.eval_near)

    def _require_gt(self) -> MeshSDF:
        if self.gt is None:
            raise NgpError(f"{self.config.data.path}: this SDF run was opened without its mesh")
        return self.gt

    # --- Task protocol -------------------------------------------------------------------
    def param_groups(self) -> list[dict]:
        return [{"params": list(self.field.encoding.parameters())}, {"params": list(self.field.mlp.parameters())}]

    def lr_factor(self, step: int, progress: float) -> float:
        return budget_decay(progress, self.config.optim.decay_start, self.config.optim.decay_final)

    def train_step(self, step: int, generator: torch.Generator) -> StepOutput:
        c = self.config.sampler
        gt = self._require_gt()
        pts = sample_training_points(gt, c.batch, c.uniform_fraction, tuple(c.near_sigmas), generator)
        target = gt(pts).to(self.device)
        pred = self.field(pts.to(self.device))
        loss = torch.mean(torch.abs(pred - target) / (target.abs() + c.mape_eps))
        return StepOutput(loss=loss, log={}, rays=pts.shape[0], samples=pts.shape[0])

    def after_step(self, step: int, generator: torch.Generator) -> None:
        return None

    @torch.no_grad()
    def validate(self, step: int, out_dir: Path | None) -> dict[str, float]:
        self._require_gt()
        pred_u = self.predict(self.eval_uniform)
        pred_n = self.predict(self.eval_near)
        return {
            "iou": iou(pred_u < 0, self.eval_uniform_gt < 0),
            "iou_near_surface": iou(pred_n < 0, self.eval_near_gt < 0),
            "mae_near_surface": float((pred_n - self.eval_near_gt).abs().mean()),
        }

    def finish(self, run_dir: Path) -> dict:
        """After training: RUN/mesh.ply (input coordinates) and its Chamfer distance to the mesh."""
        resolution = self.config.eval.mesh_resolution
        if not resolution:
            return {}
        mesh = field_mesh(self.field, resolution, self.config.eval.chunk)
        out = {**mesh_report(mesh), "chamfer": chamfer_distance(mesh, self._require_gt())}
        world = mesh.copy()
        world.vertices = self.normalization.from_unit(world.vertices)
        write_mesh(Path(run_dir) / "mesh.ply", world)
        return out

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])

    def predict(self, points: torch.Tensor) -> torch.Tensor:
        return predict(self.field, points, self.config.eval.chunk)


@torch.no_grad()
def predict(field: SdfField, points: torch.Tensor, chunk: int = 1 << 18) -> torch.Tensor:
    """Field values at points (N, 3), in chunks, on the CPU."""
    device = next(field.parameters()).device
    out = [field(p.to(device)).cpu() for p in points.split(chunk)]
    return torch.cat(out) if out else torch.zeros(0)


def field_mesh(field: SdfField, resolution: int = 256, chunk: int = 1 << 18):
    """Marching-cubes mesh (unit-cube coordinates) of the field's zero level set; the grid is
    padded with outside values, so the surface is closed even where it meets the cube."""
    return extract_mesh(lambda p: predict(field, p, chunk), resolution, pad_value=1.0)


def orbit_camera(resolution: int, azimuth: float, elevation: float, distance: float = 2.0, fov_deg: float = 35.0,
                 up: tuple[float, float, float] = (0.0, 1.0, 0.0)):
    """A pinhole camera looking at the cube centre from (azimuth, elevation) degrees about `up`."""
    import math

    basis = OrbitBasis.create(np.full(3, 0.5), up)
    focal = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    return pinhole_cameras(basis.pose(azimuth, elevation, distance)[None], resolution, resolution, focal, focal)


@torch.no_grad()
def render_normals(field: SdfField, resolution: int = 512, azimuth: float = 30.0, elevation: float = 20.0,
                   up: tuple[float, float, float] = (0.0, 1.0, 0.0), chunk: int = 1 << 16) -> np.ndarray:
    """Sphere-traced image of the zero level set, coloured by the normal (0.5 + 0.5 n) and shaded
    by a light at the camera; white background. uint8 (R, R, 3)."""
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
