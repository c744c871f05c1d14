"""Triangle: a free strength per pose. The road average is separable, so its extremes over
[0,1]^P are the means of the per-pose extremes."""
from __future__ import annotations


def free_bounds(bounds) -> tuple[float, float]:
    lo = float(bounds.dev_lo().min(axis=1).mean())
    hi = float(bounds.dev_hi().max(axis=1).mean())
    return lo, hi
