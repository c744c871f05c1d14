"""Circle: the road average at s = 1 for every pose (what endpoint testing checks)."""
from __future__ import annotations


def endpoint_bounds(bounds) -> tuple[float, float]:
    """Exact up to rounding: the forward-pass value, widened by the engine's margin."""
    value = float((bounds.f1 - bounds.f0).mean())
    return value - bounds.margin, value + bounds.margin
