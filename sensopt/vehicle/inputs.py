"""The tolerance: the largest sustained steering bias the lane budget absorbs.

From the linearised kinematic bicycle (the seed paper's Eq. 7):

    tol = 2 L CTE_budget / (v^2 T_cl^2 delta_max),   CTE_budget = (w_lane - w_vehicle) / 2

in network units (a fraction of the steering limit delta_max).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

import numpy as np

from . import defaults as _d
from ..core.errors import SensoptError


class ToleranceError(SensoptError, ValueError):
    """Parameters that do not describe a vehicle in a lane (one-line message)."""


#: The physical range of every tolerance input: (lowest, highest, unit), both ends allowed
#: except delta_max_deg's 90 degrees. Generous on purpose (a 1:10 model car to a road
#: train, walking pace to 360 km/h); what they rule out is what no vehicle is and what
#: makes tol overflow or vanish. T_cl spans the domain the T_cl window and what-if scan
#: (sensitivity.T_MIN to T_MAX).
RANGES = {
    "wheelbase": (0.01, 100.0, "m"),
    "vehicle_width": (0.01, 20.0, "m"),
    "lane_width": (0.01, 50.0, "m"),
    "speed": (0.01, 100.0, "m/s"),
    "t_cl": (1e-3, 60.0, "s"),
    "delta_max_deg": (0.01, 90.0, "deg"),  # below 90: tan(90 deg) is no steering limit
}


def check_range(name: str, values, at=None) -> None:
    """Every value of the input ``name`` (a number or an array) in its range
    (:data:`RANGES`); ``at(i)`` says where value i is in a message (default: its index in
    an array). The per-input part of :func:`check_inputs`, for a grid of one input."""
    lo, hi, unit = RANGES[name]
    try:
        v = np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ToleranceError(f"{name} must be a positive finite number, got {values!r}") from None
    if at is None:
        at = (lambda i: "") if np.ndim(values) == 0 else (lambda i: f" (value {i})")
    bad = ~(np.isfinite(v) & (v > 0))
    if bad.any():
        i = int(np.argmax(bad))
        raise ToleranceError(f"{name} must be a positive finite number, got {float(v[i])!r}{at(i)}")
    open_top = name == "delta_max_deg"  # below 90: tan(90 deg) is no steering limit
    bad = (v < lo) | ((v >= hi) if open_top else (v > hi))
    if bad.any():
        i = int(np.argmax(bad))
        span = f"at least {lo:g} and below {hi:g}" if open_top else f"between {lo:g} and {hi:g}"
        raise ToleranceError(f"{name} must be {span} {unit}, got {float(v[i])!r}{at(i)}")


def check_inputs(values: dict) -> None:
    """The one rule for tolerance inputs, on numbers or on numpy arrays of them (a grid,
    broadcast together): each in its range (:data:`RANGES`), the lane wider than the
    vehicle, and tol of the linear model finite and positive. ToleranceError names the
    first input (and grid point) that breaks it."""
    arrays = {k: np.asarray(values[k], dtype=np.float64) for k in RANGES}
    shape = np.broadcast_shapes(*(a.shape for a in arrays.values()))
    cols = {k: np.broadcast_to(a, shape).ravel() for k, a in arrays.items()}
    at = (lambda i: "") if shape == () else (lambda i: f" (grid point {i})")

    def first(bad):
        return int(np.argmax(bad))

    for k in RANGES:
        check_range(k, cols[k], at)
    bad = cols["lane_width"] <= cols["vehicle_width"]
    if bad.any():
        i = first(bad)
        raise ToleranceError(f"lane_width {float(cols['lane_width'][i])!r} m must exceed vehicle_width "
                             f"{float(cols['vehicle_width'][i])!r} m{at(i)}")
    with np.errstate(all="ignore"):
        tol = (cols["wheelbase"] * (cols["lane_width"] - cols["vehicle_width"])
               / (cols["speed"] ** 2 * cols["t_cl"] ** 2 * np.radians(cols["delta_max_deg"])))
    bad = ~(np.isfinite(tol) & (tol > 0))
    if bad.any():
        i = first(bad)
        raise ToleranceError(f"these inputs give tol = {float(tol[i])!r}, not a positive finite "
                             f"tolerance{at(i)}")


@dataclass(frozen=True)
class ToleranceInputs:
    """Every number the tolerance depends on; defaults are the seed paper's Tesla Model 3.

    Every entry point (flags, a study's or a run file's ``[certify.tolerance]``, a result's
    recorded inputs, the Python API, window, sweep and what-if) builds this record, and it
    is checked here, by :func:`check_inputs`, and nowhere else.
    """

    wheelbase: float = _d.WHEELBASE_M  # m
    vehicle_width: float = _d.VEHICLE_WIDTH_M  # m, mirrors included
    lane_width: float = _d.LANE_WIDTH_M  # m
    speed: float = _d.SPEED_MS  # m/s
    t_cl: float = _d.T_CL_S  # s, closed-loop reaction horizon
    delta_max_deg: float = _d.DELTA_MAX_DEG  # steering limit, degrees

    def __post_init__(self):
        for name in RANGES:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise ToleranceError(f"{name} must be a positive finite number, got {v!r}")
        check_inputs(self.as_dict())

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
