"""The values every config field accepts: the rules that config fields carry on their types.

`coerce` (ngpkit.tasks.config) checks a value's type (an integer, a finite number, one of a
Literal's choices); the rules here add what the type cannot say: ranges (`lr` > 0, `steps` >= 1,
`decay_start` in [0, 1]) and relations between fields (`n_min` <= `n_max`). They are applied
whenever a config is built (`build_config`, `apply_overrides`, `from_dict`), so `--set lr=-1`,
`--steps 0` or an edited config.json is a one-line error before any data is read.

Each rule sits on its field's type, `Annotated[int, at_least(1)]` (a switch, a choice or a path
needs none: its type decides), and a section's relations between its fields in its ClassVar
`relations`. Every numeric field of every registered method must have one (a test checks it,
so a new field cannot be forgotten). Sizes that are valid but too large
for this machine (a 2^30-entry hash table) are `ngpkit.tasks.memory`'s business.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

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


def rule_for(section: Any, name: str) -> Rule | None:
    """The rule of field `name` of a config section: the one on its annotated type; for a field
    whose type alone decides (a switch, a choice, a path: bool, Literal, str, optionally None),
    `ANY`; None for a number or list without one (a programming error: every range is stated)."""
    hint = typing.get_type_hints(type(section), include_extras=True).get(name)
    if typing.get_origin(hint) is Annotated:
        on_type = [m for m in hint.__metadata__ if isinstance(m, Rule)]
        if on_type:
            return on_type[0]
        hint = typing.get_args(hint)[0]
    options = [a for a in typing.get_args(hint) if a is not type(None)] \
        if typing.get_origin(hint) in (typing.Union, types.UnionType) else [hint]
    if all(o in (bool, str) or typing.get_origin(o) is Literal for o in options):
        return ANY
    return None


def check_field(section: Any, name: str, value: Any, where: str) -> None:
    """NgpError naming `where` when `value` is out of field `name`'s range (types are checked by
    `coerce`); a field without a rule is a programming error, reported as such."""
    rule = rule_for(section, name)
    if rule is None:
        raise NgpError(f"{where}: no validation rule for {type(section).__name__}.{name} "
                       "(state its range on its type: Annotated[int, at_least(1)])")
    if isinstance(value, float) and not math.isfinite(value):
        raise NgpError(f"{where}: expected a finite number, got {value!r}")
    rule.check(value, where)


# Relations between the fields of one section: (fields it needs, holds(section), message).
Relation = tuple[tuple[str, ...], Callable[[Any], bool], str]
# the coarsest grid resolution at most the finest (0: a default chosen later), for the grid models
N_MIN_AT_MOST_N_MAX: Relation = (("n_min", "n_max"), lambda s: s.n_max == 0 or s.n_min <= s.n_max,
                                 "n_min ({n_min}) must not exceed n_max ({n_max})")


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
    for needs, holds, message in getattr(section, "relations", ()):
        if set(needs) <= names and not holds(section):
            values = {n: getattr(section, n) for n in needs}
            raise NgpError(f"{_join(where, prefix + needs[0])}: {message.format(**values)}")
