"""Checks of RUN/frame.json, the method's data record (`Method.data_record`), as a run reads it
back: each field a task is built from is there and well formed, or one NgpError names it (the
caller adds the file), never a KeyError or a silently wrong transform.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from ngpkit.errors import NgpError


def _field(record: dict, key: str, parse: Callable[[Any], Any]) -> Any:
    """`parse(record[key])`; NgpError naming the field when it is missing or `parse` refuses it."""
    if not isinstance(record, dict):
        raise NgpError(f"expected an object, got {type(record).__name__}")
    if key not in record:
        raise NgpError(f"missing field '{key}'")
    try:
        return parse(record[key])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise NgpError(f"field '{key}' is malformed ({type(exc).__name__}: {str(exc)[:160]})") from None


def _finite(values: list[float], what: str) -> None:
    if not all(isinstance(v, float) and math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite numbers")


def check_normalization(value: dict) -> None:
    """A radiance run's dataset-to-method transform (also in RUN/scene.json): scale > 0, 3
    offsets, a 3x3 rotation, all finite; KeyError / TypeError / ValueError otherwise."""
    from ngpkit.cameras import Normalization

    norm = Normalization.from_dict(value)
    if len(norm.offset) != 3 or len(norm.rotation) != 3 or any(len(row) != 3 for row in norm.rotation):
        raise ValueError("need 'scale', 3 'offset' values and a 3x3 'rotation'")
    _finite([norm.scale, *norm.offset, *(v for row in norm.rotation for v in row)], "scale, offset and rotation")
    if norm.scale <= 0:
        raise ValueError(f"'scale' must be positive, got {norm.scale}")


def check_radiance_record(record: dict) -> None:
    _field(record, "normalization", check_normalization)


def _mesh_normalization(value: dict) -> None:
    center, scale = [float(v) for v in value["center"]], float(value["scale"])
    if len(center) != 3:
        raise ValueError("'center' must hold 3 numbers")
    _finite([*center, scale], "center and scale")
    if scale <= 0:
        raise ValueError(f"'scale' must be positive, got {scale}")


def check_sdf_record(record: dict) -> None:
    _field(record, "normalization", _mesh_normalization)


MAX_IMAGE_SIDE = 1 << 24  # 16.8 million pixels a side: beyond any image that fits a disk


def _image_source(value: dict) -> None:
    """The fitted image's size and encoding: whole positive width / height, a boolean `linear`."""
    for key in ("width", "height"):
        side = value[key]
        if isinstance(side, bool) or not isinstance(side, int) or not 1 <= side <= MAX_IMAGE_SIDE:
            raise ValueError(f"'{key}' must be a whole number in [1, {MAX_IMAGE_SIDE}], got {side!r}")
    if not isinstance(value["linear"], bool):
        raise ValueError(f"'linear' must be true or false, got {value['linear']!r}")


def check_image_record(record: dict) -> None:
    _field(record, "source", _image_source)
