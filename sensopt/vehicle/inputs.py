"""The tolerance: the largest sustained steering bias the lane budget absorbs.

From the linearised kinematic bicycle (the seed paper's Eq. 7):

    tol = 2 L CTE_budget / (v^2 T_cl^2 delta_max),   CTE_budget = (w_lane - w_vehicle) / 2

in network units (a fraction of the steering limit delta_max). The inputs are a
:class:`~.record.ToleranceInputs` (record.py: the vehicle's geometry in a lane at a speed
and horizon, with its checks, re-exported here where its users have always found it).
"""
from __future__ import annotations

import math

from .record import RANGES, ToleranceError, ToleranceInputs, check_inputs, check_range

__all__ = ["MIN_POSE_SPACING_M", "RANGES", "ToleranceError", "ToleranceInputs", "check_inputs", "check_range",
           "linear_tolerance", "window_poses"]


def linear_tolerance(p: ToleranceInputs = ToleranceInputs()) -> float:
    """tol in network units from the linearised kinematic bicycle."""
    return 2 * p.wheelbase * p.cte_budget / (p.speed ** 2 * p.t_cl ** 2 * p.delta_max)


#: the shortest pose spacing (m) from which the window is derived: camera poses a
#: millimetre apart are not a route (a spacing of 5e-324 m would ask for 1e300 poses)
MIN_POSE_SPACING_M = 1e-3


def window_poses(p: ToleranceInputs, spacing_m: float) -> int:
    """Poses in the window of the localised criterion: enough consecutive poses to cover
    the distance driven in one closed-loop horizon, speed * T_cl (at least 1; with the
    spacing at least MIN_POSE_SPACING_M and the inputs in their ranges, at most 6e6)."""
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ToleranceError(f"pose spacing must be a positive distance in metres, got {spacing_m!r}")
    if spacing_m < MIN_POSE_SPACING_M:
        raise ToleranceError(f"pose spacing {spacing_m!r} m (from the stations) is below "
                             f"{MIN_POSE_SPACING_M:g} m: not a distance between camera poses")
    return max(1, math.ceil(p.speed * p.t_cl / spacing_m - 1e-9))
