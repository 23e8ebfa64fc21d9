"""The registry of Instant-NGP's sampling strategies (`ngpkit.tasks.ngp_sampling.Sampling`) and
the choice of one for a scene. A new strategy is one file and one line here.

The config's `sampler` section is one of the strategies' settings (`Sampling.config_cls`), a
tagged union: `sampler:grid`, `sampler:proposal`, `sampler:uniform` on the command line, or
`sampler:auto` (the default), which the scene's kind settles when the task is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ngpkit.data.scene import Scene
from ngpkit.errors import NgpError
from ngpkit.tasks.ngp_grid import GridSampling
from ngpkit.tasks.ngp_proposal import ProposalSampling
from ngpkit.tasks.ngp_sampling import Sampling
from ngpkit.tasks.ngp_uniform import UniformSampling

SAMPLINGS: dict[str, type[Sampling]] = {cls.name: cls for cls in (GridSampling, ProposalSampling, UniformSampling)}


@dataclass
class AutoSamplerConfig:
    """Chosen by the scene: proposal networks for real captures (forward-facing, unbounded; fern
    10 min: 26.56 dB against 24.34 with the occupancy grid), the occupancy grid for objects on a
    known background (lego: its empty space and opaque surfaces need fewer samples), each with
    its default settings; pick one (`sampler:grid`, `sampler:proposal`) to change them."""

    strategy: ClassVar[str] = "auto"


SAMPLER_CONFIGS: tuple[type, ...] = (AutoSamplerConfig, *(cls.config_cls for cls in SAMPLINGS.values()))


def settled(config: Any, scene: Scene) -> Any:
    """The sampler settings a scene trains with: `config` itself, or for `sampler:auto` the
    default settings of the strategy its kind calls for."""
    if isinstance(config, AutoSamplerConfig):
        return (GridSampling if scene.kind == "object" else ProposalSampling).config_cls()
    return config


def strategy_for(config: Any) -> type[Sampling]:
    """The strategy whose settings `config` is (settled: not `sampler:auto`)."""
    for cls in SAMPLINGS.values():
        if type(config) is cls.config_cls:
            return cls
    raise NgpError(f"sampler: no sampling strategy has the settings {type(config).__name__} "
                   f"(strategies: {', '.join(SAMPLINGS)})")
