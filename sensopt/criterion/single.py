"""Square: one strength s for the whole road.

On every piece the per-pose linear bounds in s are averaged over poses before maximising,
which is tighter than averaging per-pose maxima (the poses' worst strengths differ); the
per-piece interval means bound it too, and the smaller of the two is kept.
"""
from __future__ import annotations

import numpy as np


def _side(lin: np.ndarray, box: np.ndarray, a: np.ndarray, b: np.ndarray, sign: float):
    slope = lin[..., 0].mean(axis=0)
    icpt = lin[..., 1].mean(axis=0)
    ends = np.maximum(sign * (slope * a + icpt), sign * (slope * b + icpt))
    per_piece = np.minimum(ends, sign * box.mean(axis=0))
    i = int(per_piece.argmax())
    return sign * float(per_piece[i]), float((a[i] + b[i]) / 2)


def single_bounds(bounds) -> tuple[float, float, float, float]:
    a, b = bounds.a, bounds.b
    if not (np.all(a == a[0]) and np.all(b == b[0])):
        raise ValueError("one strength for the road needs the same pieces at every pose")
    a, b = a[0], b[0]
    hi, at_hi = _side(bounds.dev_lin_hi(), bounds.dev_hi(), a, b, 1.0)
    lo, at_lo = _side(bounds.dev_lin_lo(), bounds.dev_lo(), a, b, -1.0)
    return lo, hi, at_lo, at_hi
