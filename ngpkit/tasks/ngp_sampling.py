"""How Instant-NGP places the samples of its rays: one interface, one class per strategy
(docs/design.md, "Samplers"), as nerfacc's estimators. A strategy owns its state (an occupancy
grid, proposal networks), its update rule, its losses and its render-time settings; `NgpTask`
composes field + ray frame + strategy + renderer and never asks which strategy it holds.

Adding one: a file with the strategy's settings (a dataclass: the `sampler` config section when
it is chosen) and its `Sampling` subclass, and a line in `ngpkit.tasks.ngp_samplings.SAMPLINGS`
(`ngpkit.tasks.ngp_uniform` is the worked example); `sampler:NAME` on the command line (or
`--set sampler=NAME`) then chooses it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from ngpkit.data.scene import Scene
from ngpkit.distributed import Comm, RowShare
from ngpkit.fields.ngp import GeometryRows, NgpField
from ngpkit.ops.packed_samples import PackedSamples
from ngpkit.tasks.ngp_rays import MarchedRays
from ngpkit.volume import RenderOutput


@dataclass
class SamplingContext:
    """What a strategy is built from: the scene, its settings (its `config_cls`: the `sampler`
    section), the field whose samples it places (densities for grid updates and compaction), and
    the workers it agrees with."""

    scene: Scene
    config: Any
    field: NgpField
    device: torch.device
    comm: Comm
    n_cascades: int
    contracted: bool
    ndc: bool
    box: tuple[torch.Tensor, torch.Tensor]

    @property
    def domain_scale(self) -> float:
        return float(2 ** (self.n_cascades - 1))


@dataclass
class Drawn:
    """A training batch's samples: what the differentiable pass renders, how many were marched
    (logged), and the coordinates the distortion loss measures them in (None: t)."""

    samples: PackedSamples
    marched: int
    distortion_coords: tuple[torch.Tensor, torch.Tensor] | None = None  # (midpoints, lengths) per sample
    extra: object = None  # the strategy's own, for its loss
    geometry: GeometryRows | None = None  # the field's geometry rows of `samples`, from the strategy's density pass


@dataclass
class Shading:
    """The field as inference renders it, with the held-out appearance: `field(points, dirs)`,
    its halves `geometry(points) -> (sigma, features)` and `color(features, dirs) -> rgb` (CPU
    outputs, for the packed renderer), the colour by ray `color_by_ray(features, ray_dirs,
    ray_of) -> rgb` (`render.packed.SplitField`), and the one appearance vector (or None) for
    renderers that call the field themselves."""

    field: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
    geometry: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
    color: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    color_by_ray: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
    appearance: torch.Tensor | None


class Sampling(nn.Module):
    """The interface. `name`: how the config names it (`sampler:NAME`); `config_cls`: its settings;
    `description`: what it is, for messages; `chunk`: rays per rendering chunk."""

    name: ClassVar[str]
    config_cls: ClassVar[type]
    description: ClassVar[str]
    chunk: int = 1 << 16

    def __init__(self, context: SamplingContext):
        super().__init__()
        self.context = context

    # --- training -------------------------------------------------------------------------
    def train_samples(self, rays: MarchedRays, step: int, generator: torch.Generator | RowShare,
                      jitter: torch.Tensor) -> Drawn:
        """The samples of a training batch (`jitter` (R,) in [0, 1): a start offset per ray; `generator`
        under --nproc a RowShare: draw per-ray numbers with `distributed.rand_rows`)."""
        raise NotImplementedError

    def loss(self, drawn: Drawn, weights: torch.Tensor) -> torch.Tensor | None:
        """The strategy's own loss given the rendered weights (S,) of `drawn`; None: none."""
        return None

    def after_step(self, step: int) -> None:
        """Update the strategy's state after an optimiser step (e.g. the occupancy grid)."""

    def log(self) -> dict:
        """Scalars of the last step for the training log."""
        return {}

    def parameters_by_kind(self) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
        """(grid tables, MLP weights) the optimiser trains (weight decay on the MLPs only)."""
        return [], []

    def state(self) -> dict:
        """What a checkpoint keeps, merged into the task's state."""
        return {}

    def load(self, state: dict) -> None:
        """Restore `state`."""

    # --- rendering ------------------------------------------------------------------------
    def render(self, rays: MarchedRays, background: torch.Tensor, shading: Shading, **options) -> RenderOutput:
        """Inference render of marched rays (no gradients); `options`: what `camera_renderer`
        computed for the whole image."""
        raise NotImplementedError

    def camera_renderer(self, task, cameras, index: int, near: float) -> Callable | None:
        """A chunk renderer for a whole image that shares work between pixels (see
        `ngpkit.tasks.radiance.RadianceTask.render_camera_with`), or None: pixel by pixel."""
        return None
