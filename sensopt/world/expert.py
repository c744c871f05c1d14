"""The expert: pure pursuit of a goal point on the ego-lane centreline.

For each state the rear axle is projected onto the route; the goal is the centreline point
``lookahead`` metres of station further on. With ``alpha`` the bearing of the goal relative
to the heading and ``d`` its straight-line distance, the arc through the goal tangent to the
heading has curvature ``2 sin(alpha) / d``, so the front-wheel angle is
``atan(2 L sin(alpha) / d)``, returned in network units (a fraction of ``delta_max``) and
clipped to [-1, 1].
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .vehicle import VehicleError, VehicleParams, wrap_angle

# Look-ahead as time of travel: 0.6 s (5.4 m, three ticks at the defaults). Pure pursuit
# cuts in at every change of curvature by roughly the square of the look-ahead, so shorter is
# closer: on the centreline the worst |CTE| is 0.072 m (highway) / 0.092 m (arterial) at 0.6 s
# against 0.24 / 0.31 m at 1.0 s and 0.36 / 0.48 m at 1.2 s. Below about 0.5 s the steering
# starts to jump against the 1.79 m held per tick (0.55 network units in one tick at 0.3 s
# when recovering 0.5 m), so 0.6 s is the shortest that stays smooth.
LOOKAHEAD_S = 0.6


def default_lookahead(params: VehicleParams = VehicleParams()) -> float:
    """The default look-ahead distance, m: LOOKAHEAD_S seconds of travel."""
    return LOOKAHEAD_S * params.speed


def pure_pursuit(route, states, params: VehicleParams = VehicleParams(), lookahead=None) -> np.ndarray:
    """Steering (N,) in network units that pursues the centreline ``lookahead`` m ahead."""
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise VehicleError(f"states must have shape (N, 3), got {s.shape}")
    ld = default_lookahead(params) if lookahead is None else lookahead
    if isinstance(ld, bool) or not isinstance(ld, numbers.Real) or not math.isfinite(ld) or ld <= 0:
        raise VehicleError(f"lookahead must be a positive finite number of metres, got {ld!r}")
    station, _, _, _ = route.project(s[:, 0], s[:, 1])
    gx, gy, _, _ = route.centre(station + ld)
    dx, dy = gx - s[:, 0], gy - s[:, 1]
    d = np.maximum(np.hypot(dx, dy), 1e-9)
    alpha = wrap_angle(np.arctan2(dy, dx) - s[:, 2])
    delta = np.arctan(2.0 * params.wheelbase * np.sin(alpha) / d)
    return np.clip(delta / params.delta_max, -1.0, 1.0)
