"""The registry of Instant-NGP's sampling strategies (`ngpkit.tasks.ngp_sampling.Sampling`) and
the choice of one for a scene. A new strategy is one file and one line here."""

from __future__ import annotations

from ngpkit.data.scene import Scene
from ngpkit.errors import NgpError
from ngpkit.tasks.ngp_config import NgpSampler
from ngpkit.tasks.ngp_grid import GridSampling
from ngpkit.tasks.ngp_proposal import ProposalSampling
from ngpkit.tasks.ngp_sampling import Sampling
from ngpkit.tasks.ngp_uniform import UniformSampling

SAMPLINGS: dict[str, type[Sampling]] = {cls.name: cls for cls in (GridSampling, ProposalSampling, UniformSampling)}


def strategy_for(config: NgpSampler, scene: Scene) -> type[Sampling]:
    """The strategy `sampler.strategy` names; None: `sampler.proposal` decides (proposal networks
    for real captures, the occupancy grid for objects on a known background). Options that only
    another strategy reads are an error that names them."""
    if config.strategy is not None:
        chosen = SAMPLINGS.get(config.strategy)
        if chosen is None:
            raise NgpError(f"sampler.strategy must be one of {', '.join(SAMPLINGS)}, got '{config.strategy}'")
        if config.proposal is not None and config.proposal != (chosen is ProposalSampling):
            raise NgpError(f"sampler.proposal={str(config.proposal).lower()} contradicts "
                           f"sampler.strategy={config.strategy}")
    else:
        use_proposal = config.proposal if config.proposal is not None else scene.kind != "object"
        chosen = ProposalSampling if use_proposal else GridSampling
    for other in SAMPLINGS.values():
        given = [f"sampler.{name}" for name in other.own_options if name not in chosen.own_options
                 and getattr(config, name) is not None and getattr(config, name) is not False]
        if other is not chosen and given:
            raise NgpError(f"{scene.root}: {', '.join(given)} apply to {other.description}, but this "
                           f"{scene.kind} scene {chosen.verb} (set sampler.strategy={other.name})")
    return chosen
