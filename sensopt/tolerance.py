"""The tolerance: the largest sustained steering bias the lane budget absorbs.

From the linearised kinematic bicycle (the seed paper's Eq. 7):

    tol = 2 L CTE_budget / (v^2 T_cl^2 delta_max),   CTE_budget = (w_lane - w_vehicle) / 2

in network units (a fraction of the steering limit delta_max).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

from . import defaults as _d
from .errors import SensoptError


class ToleranceError(SensoptError, ValueError):
    """Parameters that do not describe a vehicle in a lane (one-line message)."""


@dataclass(frozen=True)
class ToleranceInputs:
    """Every number the tolerance depends on; defaults are the seed paper's Tesla Model 3."""

    wheelbase: float = _d.WHEELBASE_M  # m
    vehicle_width: float = _d.VEHICLE_WIDTH_M  # m, mirrors included
    lane_width: float = _d.LANE_WIDTH_M  # m
    speed: float = _d.SPEED_MS  # m/s
    t_cl: float = _d.T_CL_S  # s, closed-loop reaction horizon
    delta_max_deg: float = _d.DELTA_MAX_DEG  # steering limit, degrees

    def __post_init__(self):
        for name in ("wheelbase", "vehicle_width", "lane_width", "speed", "t_cl", "delta_max_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
                raise ToleranceError(f"{name} must be a positive finite number, got {v!r}")
        if self.lane_width <= self.vehicle_width:
            raise ToleranceError(
                f"lane_width {self.lane_width} m must exceed vehicle_width {self.vehicle_width} m"
            )
        if self.delta_max_deg >= 90:
            raise ToleranceError(f"delta_max_deg must be below 90, got {self.delta_max_deg}")

    @property
    def cte_budget(self) -> float:
        return (self.lane_width - self.vehicle_width) / 2

    @property
    def delta_max(self) -> float:
        return math.radians(self.delta_max_deg)

    def as_dict(self) -> dict:
        return asdict(self)


def linear_tolerance(p: ToleranceInputs = ToleranceInputs()) -> float:
    """tol in network units from the linearised kinematic bicycle."""
    return 2 * p.wheelbase * p.cte_budget / (p.speed ** 2 * p.t_cl ** 2 * p.delta_max)


def window_poses(p: ToleranceInputs, spacing_m: float) -> int:
    """Poses in the window of the localised criterion: enough consecutive poses to cover
    the distance driven in one closed-loop horizon, speed * T_cl (at least 1)."""
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ToleranceError(f"pose spacing must be a positive distance in metres, got {spacing_m!r}")
    return max(1, math.ceil(p.speed * p.t_cl / spacing_m - 1e-9))
