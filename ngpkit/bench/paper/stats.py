"""The few statistics the paper claims need: Spearman's rank correlation (with the pairs two
columns order differently), reading a quality-against-time curve at a time, and the time a curve
first reaches a value."""

from __future__ import annotations

import math
from collections.abc import Sequence


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rho of two equally long columns (ties take their average rank; scipy.stats)."""
    from scipy.stats import spearmanr

    if len(a) != len(b) or len(a) < 2:
        raise ValueError(f"spearman needs two columns of the same length >= 2, got {len(a)} and {len(b)}")
    return float(spearmanr(a, b).statistic)


def swapped_pairs(names: Sequence[str], a: Sequence[float], b: Sequence[float]) -> list[tuple[str, str]]:
    """The pairs (i, j) that column `a` orders one way and `b` the other (ties in either count as
    no order), as (name ordered higher by `a`, name ordered lower by `a`)."""
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            da, db = a[i] - a[j], b[i] - b[j]
            if da * db < 0:
                pairs.append((names[i], names[j]) if da > 0 else (names[j], names[i]))
    return pairs


def value_at(curve: Sequence[tuple[float, float]], t: float, slack: float = 0.1) -> float | None:
    """The curve's value at time `t`: linear between the points around it (in log time), the last
    point's where `t` lies within `slack` of it beyond; None outside the curve. `curve`: (time,
    value) sorted by time."""
    points = [(x, y) for x, y in curve if y is not None and x > 0]
    if not points or t < points[0][0] * (1 - slack):
        return None
    if t <= points[0][0]:
        return points[0][1]
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        if x0 <= t <= x1:
            w = (math.log(t) - math.log(x0)) / max(math.log(x1) - math.log(x0), 1e-12)
            return y0 + w * (y1 - y0)
    last_t, last_y = points[-1]
    return last_y if t <= last_t * (1 + slack) else None


def time_to_reach(curve: Sequence[tuple[float, float]], target: float) -> tuple[float | None, str]:
    """When the curve first reaches `target`, linear in log time between the two points around the
    crossing (as `value_at` reads it): (time, "at"), or (the first point's time, "by") when it had
    already by then, or (None, "never") when it never does. `curve`: (time, value) sorted by time."""
    points = [(x, y) for x, y in curve if y is not None and x > 0]
    if not points:
        return None, "never"
    if points[0][1] >= target:
        return points[0][0], "by"
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        if y1 >= target:
            w = (target - y0) / (y1 - y0)
            return math.exp(math.log(x0) + w * (math.log(x1) - math.log(x0))), "at"
    return None, "never"


def rising_prefix(values: Sequence[float | None]) -> int:
    """How many leading entries rise (each above the one before): 1 for a curve that falls at once."""
    count = 1 if values and values[0] is not None else 0
    while count < len(values) and values[count] is not None and values[count] > values[count - 1]:
        count += 1
    return count
