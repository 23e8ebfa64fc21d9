"""The worked example of a sampling strategy (docs/design.md, "Samplers"): `sampler.samples`
stratified samples between each ray's bounds, uniform in t, jittered in training, with no state
to learn or update: NeRF's coarse sampling under Instant-NGP's field. Slower to converge than the
grid or the proposals (every sample costs the same, in empty space too); it exists to show what a
strategy is made of: this file (its settings and its `Sampling`) and one line in
`ngpkit.tasks.ngp_samplings`; `sampler:uniform` on the command line then chooses it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, ClassVar

import torch

from ngpkit.distributed import RowShare, rand_rows
from ngpkit.render.shading import render_intervals
from ngpkit.samplers.proposal import packed_from_edges
from ngpkit.tasks.ngp_rays import MarchedRays
from ngpkit.tasks.ngp_sampling import Drawn, Sampling, Shading
from ngpkit.tasks.validation import at_least
from ngpkit.volume import RenderOutput


@dataclass
class UniformRenderConfig:
    """Render-time settings of uniform sampling."""

    samples: Annotated[int | None, at_least(1)] = None
    """Samples per ray when rendering; None: `sampler.samples`."""


@dataclass
class UniformSamplerConfig:
    """Stratified samples uniform in t between each ray's bounds (the worked example of a strategy)."""

    strategy: ClassVar[str] = "uniform"
    samples: Annotated[int, at_least(1)] = 32
    """Samples per ray."""
    render: UniformRenderConfig = field(default_factory=UniformRenderConfig)


class UniformSampling(Sampling):
    name = "uniform"
    config_cls = UniformSamplerConfig
    description = "uniform sampling"
    chunk = 1 << 12

    def edges(self, rays: MarchedRays, k: int, generator: torch.Generator | RowShare | None) -> torch.Tensor:
        """(R, k + 1) interval edges: k equal strata of [t_near, t_far], shifted by one jitter per
        stratum in training (the strata stay contiguous: edge i moves by a fraction of its stratum)."""
        t_near, t_far = rays.t_near.float(), torch.maximum(rays.t_far, rays.t_near).float()
        u = torch.linspace(0.0, 1.0, k + 1).expand(len(rays), k + 1)
        if generator is not None:  # move the inner edges inside their strata
            shift = (rand_rows(generator, len(rays), k - 1) - 0.5) / k
            u = torch.cat([u[:, :1], u[:, 1:-1] + shift, u[:, -1:]], dim=1)
        return t_near[:, None] + (t_far - t_near)[:, None] * u

    def train_samples(self, rays: MarchedRays, step: int, generator: torch.Generator | RowShare,
                      jitter: torch.Tensor) -> Drawn:
        k = self.context.config.samples
        return Drawn(packed_from_edges(self.edges(rays, k, generator)), k * len(rays))

    @torch.no_grad()
    def render(self, rays: MarchedRays, background: torch.Tensor, shading: Shading, **options) -> RenderOutput:
        config, device = self.context.config, self.context.device
        edges = self.edges(rays, config.render.samples or config.samples, None).to(device)
        out = render_intervals(self.context.field, rays.origins.to(device), rays.dirs.to(device),
                               None if rays.view_dirs is None else rays.view_dirs.to(device),
                               0.5 * (edges[:, 1:] + edges[:, :-1]), edges[:, 1:] - edges[:, :-1], shading.appearance,
                               background.to(device))
        return RenderOutput(rgb=out.rgb.cpu(), depth=out.depth.cpu(), opacity=out.opacity.cpu())
