"""The expert: pure pursuit of a goal point on the ego-lane centreline, and the teacher
the students learn from.

For each state the rear axle is projected onto the route; the goal is the centreline point
``lookahead`` metres of station further on. With ``alpha`` the bearing of the goal relative
to the heading and ``d`` its straight-line distance, the arc through the goal tangent to the
heading has curvature ``2 sin(alpha) / d``, so the front-wheel angle is
``atan(2 L sin(alpha) / d)``, returned in network units (a fraction of ``delta_max``) and
clipped to [-1, 1].

A student sees one frame: its command can only be a function of the pose. Under the ideal
loop pure pursuit is such a function and teaches directly. Under a loop with latency and an
actuator, pure pursuit from the visible pose is unstable at a 0.6 s look-ahead and cuts the
corners at a longer one, and the expert that keeps its lane (the Smith predictor of
:func:`.closedloop.expert_policy`) uses a hidden state the camera does not show, so labels
from it are not a function of the image. The teacher is then :func:`preview_pursuit`: pure
pursuit at a longer look-ahead for the offset, with the corner cut removed and the road
curvature fed forward from further along, so the wheel turns in before the delay would
make it late. Both are functions of the pose alone (docs/closedloop.md has the sweep).
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .plant import LoopSpec
from .vehicle import VehicleError, VehicleParams, wrap_angle

# Look-ahead as time of travel: 0.6 s (5.4 m, three ticks at the defaults). Pure pursuit
# cuts in at every change of curvature by roughly the square of the look-ahead, so shorter is
# closer: on the centreline the worst |CTE| is 0.072 m (highway) / 0.092 m (arterial) at 0.6 s
# against 0.24 / 0.31 m at 1.0 s and 0.36 / 0.48 m at 1.2 s. Below about 0.5 s the steering
# starts to jump against the 1.79 m held per tick (0.55 network units in one tick at 0.3 s
# when recovering 0.5 m), so 0.6 s is the shortest that stays smooth.
LOOKAHEAD_S = 0.6

# The teacher under a delayed loop (docs/closedloop.md, "The teacher"): 1.0 s look-ahead for
# the offset and the curvature 0.6 s ahead fed forward; the best pair of the sweep on both
# routes (worst |CTE| after the first second 0.31 m highway, 0.51 m arterial).
PREVIEW_LOOKAHEAD_S = 1.0
PREVIEW_S = 0.6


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


def preview_pursuit(route, states, params: VehicleParams = VehicleParams(),
                    lookahead_s: float = PREVIEW_LOOKAHEAD_S, preview_s: float = PREVIEW_S) -> np.ndarray:
    """Steering (N,) in network units for a loop with delay, from the pose alone.

    ``pure_pursuit(pose) - pure_pursuit(centreline pose at the same station)`` corrects the
    offset and heading error (zero on the centreline, so no corner is cut), and the
    kinematic wheel angle of the centreline curvature ``preview_s`` seconds of travel ahead
    steers the road itself."""
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise VehicleError(f"states must have shape (N, 3), got {s.shape}")
    for name, v in (("lookahead_s", lookahead_s), ("preview_s", preview_s)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v < 0:
            raise VehicleError(f"{name} must be a non-negative finite number of seconds, got {v!r}")
    ld = lookahead_s * params.speed
    station, _, _, _ = route.project(s[:, 0], s[:, 1])
    x, y, psi, _ = route.centre(station)
    _, _, _, kappa = route.centre(station + preview_s * params.speed)
    on_line = np.stack([x, y, psi], axis=1)
    u = (pure_pursuit(route, s, params, ld) - pure_pursuit(route, on_line, params, ld)
         + np.arctan(params.wheelbase * kappa) / params.delta_max)
    return np.clip(u, -1.0, 1.0)


def teacher(route, states, params: VehicleParams = VehicleParams(), loop=None) -> np.ndarray:
    """The labels a student learns from at ``states``: pure pursuit under the ideal loop
    (``loop`` None or ideal, the first studies' labels bit for bit), preview pursuit under
    any other."""
    if loop is None or loop == LoopSpec.ideal(loop.rate_hz):
        return pure_pursuit(route, states, params)
    return preview_pursuit(route, states, params)
