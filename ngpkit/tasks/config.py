"""The config sections every method shares, and the machinery that makes one config tree per
method: dotted overrides (presets, ablations, `--set`), type checks, and JSON round trips.

A method's config is a dataclass of sections (`data`, `model`, `sampler`, `optim`, `loop`); each
field's docstring is its help text, so `ngp train --help` lists every field with its default
(the CLI is generated from these classes by tyro), and its value rule sits on its type
(`Annotated[int, at_least(1)]`, `ngpkit.tasks.validation`). A section may be a tagged union: one
of several dataclasses, each with a ClassVar `strategy` naming it (Instant-NGP's `sampler`: tyro
subcommands `sampler:grid`, `sampler:proposal`; `--set sampler=grid`; `"strategy": "grid"` in
JSON). Presets and ablations are dicts of dotted overrides, e.g. {"model.layers": 4}: values of
the same tree. See docs/design.md, "Configs".
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import tyro

from ngpkit.errors import NgpError
from ngpkit.tasks.validation import SEED_LIMIT, at_least, between, check_field, fraction, positive, validate_config

SceneKind = Literal["auto", "object", "forward-facing", "unbounded"]
Background = Literal["auto", "white", "black", "random", "none"]


def alias(*names: str):
    """A short CLI spelling of a config field (e.g. --steps for --loop.steps)."""
    return tyro.conf.arg(aliases=names)


@dataclass
class SceneData:
    """The posed images to train on and how to read them."""

    path: str = ""
    """Dataset folder or file, in any registered format (`ngp data info` says which)."""
    downscale: Annotated[int, alias("--downscale"), at_least(1)] = 1
    """Downscale the images by this integer factor (intrinsics follow)."""
    strict: Annotated[bool, alias("--strict")] = False
    """A missing image is an error (by default such frames are skipped with one warning)."""
    scene_kind: Annotated[SceneKind, alias("--scene-kind")] = "auto"
    """What the scene is; auto: detected from the cameras (see `ngp data info`)."""
    background: Annotated[Background, alias("--background")] = "auto"
    """What transparent pixels mean; auto: the dataset's own convention."""
    train_views: Annotated[int | None, at_least(1)] = None
    """Keep only this many evenly spaced training views (NeRF's 25 / 50 image ablations)."""
    cache_dir: Annotated[str, alias("--cache-dir")] = ""
    """Decode the images once into a memory-mapped uint8 cache in this folder and train from it, so
    memory does not grow with the capture (reused by later runs); default: only images above 2 GiB
    decoded are cached, in $NGP_CACHE_DIR or ~/.cache/ngpkit/images."""
    in_memory: Annotated[bool, alias("--in-memory")] = False
    """Decode every image into RAM whatever its size (no cache)."""
    allow_outside_paths: Annotated[bool, alias("--allow-outside-paths")] = False
    """Read images, masks and depth maps that the dataset's files name outside its folder (`..`,
    absolute paths, links out); by default such a path is an error naming the frame and the path."""


@dataclass
class Loop:
    """When training stops, validates, logs and saves."""

    steps: Annotated[int, alias("--steps"), at_least(1)] = 20000
    """Stop after this many optimizer steps (lifted when only --max-minutes is given)."""
    max_minutes: Annotated[float | None, alias("--max-minutes"), positive()] = None
    """Stop within this many minutes of wall clock for the whole run: loading, training, validation and
    the final save, over every resumed session (the viewer's pause excluded)."""
    val_every: Annotated[int, alias("--val-every"), at_least(0)] = 1000
    """Validate every this many steps (0: only at the end)."""
    val_minutes: Annotated[float | None, alias("--val-minutes"), at_least(0)] = None
    """Also validate every this many training minutes."""
    val_views: Annotated[int, at_least(1)] = 3
    """Held-out views scored at each validation (radiance fields)."""
    checkpoint_every: Annotated[int, at_least(0)] = 2000
    """Save a checkpoint every this many steps (0: only at the end)."""
    checkpoint_minutes: Annotated[float, alias("--checkpoint-minutes"), at_least(0)] = 5.0
    """Also save one every this many minutes of training (0: by steps only): a crash or kill -9
    loses at most this much training."""
    log_every: Annotated[int, at_least(1)] = 25
    """Write a record to RUN/metrics.jsonl (and TensorBoard) every this many steps."""
    log_seconds: Annotated[float, alias("--log-every"), at_least(0)] = 30.0
    """Seconds between plain progress lines when stderr is not a terminal (a log file, a cluster job)."""
    seed: Annotated[int, alias("--seed"), between(0, SEED_LIMIT - 1)] = 0
    """Seed of the initial weights and of every random draw."""
    progress: Annotated[bool, alias("--progress")] = True
    """Show progress: a bar in a terminal, else a plain line every log_seconds."""
    tensorboard: bool = True
    """Write TensorBoard logs to RUN/tb."""


@dataclass
class Optim:
    """Adam and its learning rate."""

    lr: Annotated[float, alias("--lr"), positive()] = 1e-2
    """Base learning rate."""
    betas: Annotated[tuple[float, float], between(0, 1, open_high=True, each=True, min_len=2)] = (0.9, 0.99)
    """Adam's beta1, beta2."""
    eps: Annotated[float, positive()] = 1e-15
    """Adam's epsilon."""


@dataclass
class FitOptim(Optim):
    """Adam with a constant learning rate, then an exponential decay over the end of the budget."""

    decay_start: Annotated[float, fraction()] = 0.5
    """Fraction of the budget (steps or minutes) after which the learning rate decays."""
    decay_final: Annotated[float, between(0, 1, open_low=True)] = 0.1
    """Learning-rate factor reached at the end (1: constant)."""


def budget_decay(progress: float, start: float, final: float) -> float:
    """1 until `start` of the budget, then exponential down to `final` at its end."""
    if progress <= start or final >= 1.0:
        return 1.0
    return final ** min(1.0, (progress - start) / max(1e-9, 1.0 - start))


# --- dotted paths -----------------------------------------------------------------------------


def field_paths(config: Any, prefix: str = "") -> dict[str, tuple[Any, dataclasses.Field]]:
    """'section.field' -> (the section object, its Field) for every leaf of a config tree."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.update(field_paths(value, path + "."))
        else:
            out[path] = (config, f)
    return out


TAG = "strategy"  # the ClassVar (and JSON key) naming the variant of a tagged-union section


def union_variants(tp: Any) -> dict[str, type] | None:
    """{tag: dataclass} of a tagged-union section's annotated type; None for any other type."""
    if typing.get_origin(tp) not in (typing.Union, types.UnionType):
        return None
    options = [typing.get_args(a)[0] if typing.get_origin(a) is Annotated else a for a in typing.get_args(tp)]
    if not options or not all(dataclasses.is_dataclass(o) and hasattr(o, TAG) for o in options):
        return None
    return {getattr(o, TAG): o for o in options}


def union_sections(config: Any, prefix: str = "") -> dict[str, tuple[Any, str, dict[str, type]]]:
    """'path' -> (the parent section, the field name, {tag: variant}) for every tagged-union
    section of a config tree."""
    out = {}
    hints = _hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if not dataclasses.is_dataclass(value):
            continue
        variants = union_variants(hints[f.name])
        if variants is not None:
            out[prefix + f.name] = (config, f.name, variants)
        out.update(union_sections(value, f"{prefix}{f.name}."))
    return out


def resolve_key(config: Any, key: str) -> str:
    """The dotted path `key` names: itself, or a bare field name that is unique in the tree."""
    paths = field_paths(config)
    key = key.replace("-", "_")
    if key in paths:
        return key
    for section, (parent, attr, variants) in union_sections(config).items():  # a field of another variant
        if key.startswith(section + "."):
            rest = key[len(section) + 1:]
            owners = [tag for tag, cls in variants.items() if rest in field_paths(cls())]
            if owners:
                current = getattr(getattr(parent, attr), TAG)
                raise NgpError(f"{key} is a setting of {section}:{owners[0]}, and this config's {section} is "
                               f"{section}:{current} (choose it first: {section}:{owners[0]} on the command line, "
                               f"--set {section}={owners[0]})")
    matches = [p for p in paths if p.split(".")[-1] == key]
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise NgpError(f"'{key}' is ambiguous: say which of {', '.join(matches)}")
    raise NgpError(f"{type(config).__name__} has no field '{key}' (fields: {', '.join(sorted(paths))})")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def coerce(value: Any, tp: Any, where: str) -> Any:
    """`value` checked against (and converted to) the annotated type `tp`; NgpError naming `where`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        if value not in args:
            raise NgpError(f"{where}: expected one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return coerce(value, option, where)
            except NgpError as exc:
                errors.append(str(exc))
        raise NgpError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise NgpError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise NgpError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(coerce(v, a, where) for v, a in zip(value, args))
    if tp is bool:
        if not isinstance(value, bool):
            raise NgpError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise NgpError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise NgpError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise NgpError(f"{where}: expected a string, got {value!r}")
        return value
    raise NgpError(f"{where}: unsupported field type {_type_name(tp)}")


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=False)


def apply_overrides(config: Any, overrides: dict[str, Any], what: str = "--set") -> Any:
    """A copy of `config` with each dotted (or unique bare) key set to its type-checked value; a
    tagged-union section's own path set to a tag (`sampler=grid`) switches it to that variant's
    defaults (keys after it then set the variant's fields)."""
    config = copy_config(config)
    for key, value in overrides.items():
        unions = union_sections(config)
        if key.replace("-", "_") in unions:
            parent, attr, variants = unions[key.replace("-", "_")]
            if value not in variants:
                raise NgpError(f"{what} {key}: expected one of {', '.join(variants)}, got {value!r}")
            if getattr(getattr(parent, attr), TAG) != value:
                setattr(parent, attr, variants[value]())
            continue
        paths = field_paths(config)
        path = resolve_key(config, key)
        section, f = paths[path]
        value = coerce(value, _hints(type(section))[f.name], f"{what} {path}")
        check_field(section, f.name, value, f"{what} {path}")
        setattr(section, f.name, value)
    return validate_config(config, what)


def parse_set(pairs: list[str]) -> dict[str, Any]:
    """--set KEY=VALUE pairs -> {key: value}; values are JSON (1e-3, true, [0.9, 0.99]) or plain strings."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise NgpError(f"--set expects KEY=VALUE, got '{pair}'")
        key, text = pair.split("=", 1)
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text
    return out


# --- copies and JSON --------------------------------------------------------------------------


def copy_config(config: Any) -> Any:
    return from_dict(type(config), to_dict(config))


def to_dict(config: Any) -> dict:
    """A JSON-able nested dict of a config tree (tuples become lists; a tagged-union section
    carries its variant's tag under "strategy")."""
    return json.loads(json.dumps(_plain(config)))


def _plain(value: Any) -> Any:
    if not dataclasses.is_dataclass(value):
        return value
    tag = {TAG: getattr(value, TAG)} if hasattr(type(value), TAG) else {}
    return {**tag, **{f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}}


def from_dict(cls: type, values: dict, where: str = "config") -> Any:
    """A config tree from `to_dict`'s output; missing fields take their defaults, unknown keys,
    ill-typed and out-of-range values are errors naming the field (`ngpkit.tasks.validation`)."""
    return validate_config(_from_dict(cls, values, where), where)


def _from_dict(cls: type, values: dict, where: str) -> Any:
    if not isinstance(values, dict):
        raise NgpError(f"{where}: expected an object, got {type(values).__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)} | ({TAG} if hasattr(cls, TAG) else set())
    unknown = sorted(set(values) - names)
    if unknown:
        raise NgpError(f"{where}: unknown field '{unknown[0]}' for {cls.__name__} (a run from another version?)")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        tp = hints[f.name]
        variants = union_variants(tp)
        if variants is not None:
            tag = values[f.name].get(TAG) if isinstance(values[f.name], dict) else None
            if tag not in variants:
                raise NgpError(f"{where}.{f.name}.{TAG}: expected one of {', '.join(variants)}, got {tag!r}")
            kwargs[f.name] = _from_dict(variants[tag], values[f.name], f"{where}.{f.name}")
        elif dataclasses.is_dataclass(tp):
            kwargs[f.name] = _from_dict(tp, values[f.name], f"{where}.{f.name}")
        else:
            kwargs[f.name] = coerce(values[f.name], tp, f"{where}.{f.name}")
    return cls(**kwargs)
