"""The values every config field accepts: one rule per field of every method's config tree.

`coerce` (ngpkit.tasks.config) checks a value's type (an integer, a finite number, one of a
Literal's choices); the rules here add what the type cannot say: ranges (`lr` > 0, `steps` >= 1,
`decay_start` in [0, 1]) and relations between fields (`n_min` <= `n_max`). They are applied
whenever a config is built (`build_config`, `apply_overrides`, `from_dict`), so `--set lr=-1`,
`--steps 0` or an edited config.json is a one-line error before any data is read.

`RULES` is keyed by "Section.field" (the section's class name, for a field whose range differs
between methods) or by the bare field name; every field of every registered method must have
one (a test checks it, so a new field cannot be forgotten). Sizes that are valid but too large
for this machine (a 2^30-entry hash table) are `ngpkit.tasks.memory`'s business.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ngpkit.errors import NgpError

SEED_LIMIT = 2**32  # numpy's seeds are 32-bit


@dataclass(frozen=True)
class Rule:
    """What a field accepts beyond its type: `low` <= value <= `high` (`open_low` / `open_high`
    exclude the bound), or exactly `also` (e.g. 0 for "off" / "auto"). `each`: the rule applies
    to every element of a tuple, which needs at least `min_len` elements. A rule with no bounds
    says the type alone decides (booleans, choices, paths)."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    also: tuple = ()
    each: bool = False
    min_len: int = 0
    meaning: str = ""  # what a special value in `also` means, for the message

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            text = (f"in {'(' if self.open_low else '['}{_num(self.low)}, {_num(self.high)}"
                    f"{')' if self.open_high else ']'}")
        elif self.low is not None:
            text = f"{'above' if self.open_low else 'at least'} {_num(self.low)}"
        elif self.high is not None:
            text = f"{'below' if self.open_high else 'at most'} {_num(self.high)}"
        else:
            return "any value of its type"
        if self.also:
            text += f" or {', '.join(_num(v) for v in self.also)}" + (f" ({self.meaning})" if self.meaning else "")
        return text

    def accepts(self, value: Any) -> bool:
        if value is None or isinstance(value, (bool, str)):
            return True  # the type decides (Optional fields, switches, choices)
        if value in self.also:
            return True
        if self.low is not None and (value < self.low or (self.open_low and value == self.low)):
            return False
        return not (self.high is not None and (value > self.high or (self.open_high and value == self.high)))

    def check(self, value: Any, where: str) -> None:
        if self.each and isinstance(value, (tuple, list)):
            if len(value) < self.min_len:
                raise NgpError(f"{where}: needs at least {self.min_len} value(s), got {len(value)}")
            for i, v in enumerate(value):
                if not self.accepts(v):
                    raise NgpError(f"{where}: element {i} must be {self.describe()}, got {_num(v)}")
            return
        if not self.accepts(value):
            raise NgpError(f"{where}: must be {self.describe()}, got {_num(value)}")

    def violations(self) -> list[Any]:
        """Values just outside the rule (of one element, for an `each` rule): tests check that
        each is refused."""
        out = []
        if self.low is not None:
            step = 0 if self.open_low else (1 if float(self.low).is_integer() else abs(self.low) * 0.5 or 1)
            out.append(self.low - step)
        if self.high is not None:
            step = 0 if self.open_high else (1 if float(self.high).is_integer() else abs(self.high) * 0.5 or 1)
            out.append(self.high + step)
        return [v for v in out if v not in self.also]


def _num(value: Any) -> str:
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value)) if abs(value) >= 1 or value == 0 else repr(value)
    return repr(value)


ANY = Rule()  # the type alone decides: booleans, Literal choices, paths


def at_least(n: float, **kw) -> Rule:
    return Rule(low=n, **kw)


def positive(**kw) -> Rule:
    return Rule(low=0, open_low=True, **kw)


def between(low: float, high: float, **kw) -> Rule:
    return Rule(low=low, high=high, **kw)


def fraction(**kw) -> Rule:
    return Rule(low=0, high=1, **kw)


RULES: dict[str, Rule] = {
    # data
    "path": ANY,  # existence is the reader's check, with the file named
    "downscale": at_least(1),
    "strict": ANY,
    "scene_kind": ANY,
    "background": ANY,
    "train_views": at_least(1),
    "cache_dir": ANY,
    "in_memory": ANY,
    "margin": between(0, 0.5, open_high=True),
    "sign": ANY,
    # loop
    "steps": at_least(1),
    "max_minutes": positive(),
    "val_every": at_least(0),
    "val_minutes": at_least(0),
    "val_views": at_least(1),
    "checkpoint_every": at_least(0),
    "checkpoint_minutes": at_least(0),
    "log_every": at_least(1),
    "log_seconds": at_least(0),
    "seed": between(0, SEED_LIMIT - 1),
    "progress": ANY,
    "tensorboard": ANY,
    # optimizer and schedules
    "lr": positive(),
    "betas": between(0, 1, open_high=True, each=True, min_len=2),
    "eps": positive(),
    "weight_decay": at_least(0),
    "NgpOptim.decay_start": at_least(0),
    "FitOptim.decay_start": fraction(),
    "decay_every": at_least(1),
    "decay_factor": between(0, 1, open_low=True),
    "decay_final": between(0, 1, open_low=True),
    "budget_decay_start": fraction(),
    "budget_decay_final": between(0, 1, open_low=True),
    "lr_final": positive(),
    "decay_steps": at_least(1),
    # grids and MLPs
    "encoding": ANY,
    "n_levels": between(1, 64),
    "n_features": between(1, 64),
    "log2_T": between(1, 30),
    "n_min": at_least(1),
    "n_max": at_least(1),
    "ImageModel.n_max": at_least(1, also=(0,), meaning="the image's larger side"),
    "hidden": at_least(1),
    "n_hidden": at_least(0),
    "density_layers": at_least(0),
    "color_layers": at_least(0),
    "appearance_dim": between(0, 256),
    "freq_bands": between(0, 32),
    "precision": ANY,
    "contraction": ANY,
    "pose_refine": ANY,
    "pose_lr": positive(),
    "pose_rotation_l2": at_least(0),
    "pose_translation_l2": at_least(0),
    "pos_freqs": between(0, 32),
    "dir_freqs": between(0, 32),
    "depth": at_least(1),
    "width": at_least(1),
    "skip_layer": at_least(-1),
    "use_viewdirs": ANY,
    # samplers
    "target_samples": at_least(1),
    "initial_rays": at_least(1),
    "min_rays": at_least(1),
    "max_rays": at_least(1),
    "random_background": ANY,
    "pixel_jitter": ANY,
    "compact": ANY,
    "compact_round": at_least(1),
    "ndc": ANY,
    "strategy": ANY,  # one of ngpkit.tasks.ngp_samplings.SAMPLINGS, checked when the task is built
    "proposal": ANY,
    "proposal_samples": at_least(2, each=True, min_len=1),
    "proposal_n_max": at_least(1, each=True, min_len=1),
    "samples_per_ray": at_least(1),
    "proposal_loss": at_least(0),
    "proposal_anneal_steps": at_least(0),
    "proposal_min_near": at_least(0),
    "proposal_near_fraction": between(0, 1, open_high=True),
    "render_proposal_stride": at_least(1),
    "render_proposal_samples": at_least(2, each=True, min_len=1),
    "render_samples_per_ray": at_least(1),
    "alpha_threshold": between(0, 1, open_high=True),
    "render_alpha_threshold": between(0, 1, open_high=True),
    "distortion": at_least(0),
    "near_gradient_distance": at_least(0),
    "grid_resolution": at_least(1),
    "grid_every": at_least(1),
    "grid_warmup": at_least(0),
    "grid_decay": fraction(),
    "grid_threshold": at_least(0),
    "render_grid_threshold": at_least(0),
    "cone_angle": at_least(0),
    "max_samples_per_ray": at_least(1),
    "rays": at_least(1),
    "n_coarse": at_least(1),
    "n_fine": at_least(0),
    "perturb": ANY,
    "raw_noise_std": at_least(0),
    "pass_samples": at_least(1),
    "batch": at_least(1),
    "uniform_fraction": fraction(),
    "near_sigmas": positive(each=True, min_len=1),
    "mape_eps": positive(),
    # evaluation
    "crop": fraction(each=True, min_len=3),
    "crop_zoom": at_least(1),
    "val_max_pixels": at_least(1),
    "render_chunk": at_least(1),
    # streamed (gigapixel) image fits
    "stream": ANY,
    "stream_pixels": at_least(1),
    "tile": between(8, 4096),
    "tiles_per_step": at_least(1),
    "crop_max": at_least(1),
    "val_crops": at_least(1),
    "val_crop_size": at_least(1),
    "points": at_least(1),
    "sigma": positive(),
    "chunk": at_least(1),
    "mesh_resolution": at_least(2, also=(0,), meaning="no mesh"),
}


def rule_for(section: Any, name: str) -> Rule | None:
    """The rule of field `name` of a config section: "Section.name", else "name"."""
    return RULES.get(f"{type(section).__name__}.{name}", RULES.get(name))


def check_field(section: Any, name: str, value: Any, where: str) -> None:
    """NgpError naming `where` when `value` is out of field `name`'s range (types are checked by
    `coerce`); a field without a rule is a programming error, reported as such."""
    rule = rule_for(section, name)
    if rule is None:
        raise NgpError(f"{where}: no validation rule for {type(section).__name__}.{name} "
                       "(add one to ngpkit.tasks.validation.RULES)")
    if isinstance(value, float) and not math.isfinite(value):
        raise NgpError(f"{where}: expected a finite number, got {value!r}")
    rule.check(value, where)


# Relations between the fields of one section: (fields it needs, holds(section), message).
Relation = tuple[tuple[str, ...], Callable[[Any], bool], str]
RELATIONS: tuple[Relation, ...] = (
    (("n_min", "n_max"), lambda s: s.n_max == 0 or s.n_min <= s.n_max, "n_min ({n_min}) must not exceed n_max ({n_max})"),
    (("min_rays", "max_rays"), lambda s: s.min_rays <= s.max_rays,
     "min_rays ({min_rays}) must not exceed max_rays ({max_rays})"),
    (("skip_layer", "depth"), lambda s: s.skip_layer < s.depth,
     "skip_layer ({skip_layer}) must be below depth ({depth}), or -1 for none"),
    (("proposal_samples", "proposal_n_max"), lambda s: len(s.proposal_samples) == len(s.proposal_n_max),
     "proposal_samples {proposal_samples} and proposal_n_max {proposal_n_max} need one entry per proposal network"),
    (("render_proposal_samples", "proposal_n_max"),
     lambda s: s.render_proposal_samples is None or len(s.render_proposal_samples) == len(s.proposal_n_max),
     "render_proposal_samples {render_proposal_samples} and proposal_n_max {proposal_n_max} need one entry per "
     "proposal network"),
    (("crop",), lambda s: s.crop[2] > 0 and s.crop[0] + s.crop[2] <= 1 and s.crop[1] + s.crop[2] <= 1,
     "crop {crop}: the square (left, top, size) must have a size above 0 and lie inside the image"),
)


def _join(where: str, path: str) -> str:
    return f"{where}.{path}" if where.endswith("config") else f"{where} {path}" if where else path


def validate_config(config: Any, where: str = "config") -> Any:
    """Check every field of a config tree (or of one section) against its rule and every
    relation; returns `config`. Errors name the field as `where` + its dotted path."""
    _validate(config, "", where)
    return config


def _validate(section: Any, prefix: str, where: str) -> None:
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            _validate(value, path + ".", where)
        else:
            check_field(section, f.name, value, _join(where, path))
    names = {f.name for f in dataclasses.fields(section)}
    for needs, holds, message in RELATIONS:
        if set(needs) <= names and not holds(section):
            values = {n: getattr(section, n) for n in needs}
            raise NgpError(f"{_join(where, prefix + needs[0])}: {message.format(**values)}")
