"""Instant-NGP runs saved by earlier versions, read as they were trained.

Those kept one flat `sampler` section (29 fields: the training rays, both strategies' settings,
their render-time settings, NDC and the regularisers), where the strategy was
`sampler.strategy`, else `sampler.proposal`, else the scene's kind. Today's config splits it
into `rays`, `sampler` (one strategy's settings, render-time ones under `sampler.render`) and
`regularize` (`ngpkit.tasks.ngp_config`). `upgrade_saved_config` maps an old run's config.json
onto that tree; fields of the strategy the run did not use are dropped (nothing read them).
"""

from __future__ import annotations

from typing import Any

from ngpkit.errors import NgpError

# flat sampler field -> (section, field) of today's tree
_RAYS = ("target_samples", "initial_rays", "min_rays", "max_rays", "random_background", "pixel_jitter", "ndc")
_REGULARIZE = ("near_gradient_distance", "distortion")
_GRID = {"compact": "compact", "compact_round": "compact_round", "alpha_threshold": "alpha_threshold",
         "grid_resolution": "resolution", "grid_every": "update_every", "grid_warmup": "warmup",
         "grid_decay": "decay", "grid_threshold": "threshold", "cone_angle": "cone_angle",
         "max_samples_per_ray": "max_samples_per_ray",
         "render_alpha_threshold": "render.alpha_threshold", "render_grid_threshold": "render.grid_threshold"}
_PROPOSAL = {"proposal_samples": "samples", "proposal_n_max": "n_max", "samples_per_ray": "field_samples",
             "proposal_min_near": "min_near", "proposal_near_fraction": "near_fraction",
             "proposal_anneal_steps": "anneal_steps", "proposal_loss": "loss_weight",
             "render_proposal_stride": "render.stride", "render_proposal_samples": "render.samples",
             "render_samples_per_ray": "render.field_samples"}
_UNIFORM = {"samples_per_ray": "samples", "render_samples_per_ray": "render.samples"}
_BY_STRATEGY = {"grid": _GRID, "proposal": _PROPOSAL, "uniform": _UNIFORM, "auto": {}}
# what runs saved before a flat field existed were trained with
_FLAT_DEFAULTS = {"proposal": False, "near_gradient_distance": 0.0, "proposal_near_fraction": 0.0}


def is_flat(values: dict) -> bool:
    """Whether a saved config tree has the earlier flat sampler section (today's has `rays`)."""
    return isinstance(values.get("sampler"), dict) and "rays" not in values


def upgrade_saved_config(values: dict, scene_kind: str | None = None, where: str = "config.json") -> dict:
    """`values` (a config.json's "config") in today's tree; unchanged if it already is.
    `scene_kind`: the kind of the scene the run trained on (its scene.json), which chose the
    strategy of a run that named none: proposal networks unless an object."""
    if not isinstance(values, dict) or not is_flat(values):
        return values
    flat = {**_FLAT_DEFAULTS, **values["sampler"]}
    strategy, proposal = flat.pop("strategy", None), flat.pop("proposal")
    if strategy is None:
        if proposal is None:  # the scene chose; "auto" (the defaults) where the run does not say what it was
            proposal = None if scene_kind is None else scene_kind != "object"
        strategy = "auto" if proposal is None else "proposal" if proposal else "grid"
    if strategy not in _BY_STRATEGY:
        raise NgpError(f"{where}: sampler.strategy must be one of {', '.join(_BY_STRATEGY)}, got {strategy!r}")
    out = {key: value for key, value in values.items() if key != "sampler"}
    out["rays"] = {name: flat.pop(name) for name in _RAYS if name in flat}
    out["regularize"] = {name: flat.pop(name) for name in _REGULARIZE if name in flat}
    sampler: dict[str, Any] = {"strategy": strategy}
    for old, new in _BY_STRATEGY[strategy].items():
        if old in flat:
            section, _, name = new.rpartition(".")
            (sampler.setdefault(section, {}) if section else sampler)[name] = flat[old]
    out["sampler"] = sampler
    return out
