"""The vehicle record, and the vehicle in a lane at a speed: the tolerance inputs.

:class:`Vehicle` is the one record of a vehicle: its geometry (``wheelbase``,
``vehicle_width`` with mirrors), its road-wheel steering limit (``delta_max_deg``) and,
where they are known, its single-track dynamics (``mass``, ``yaw_inertia``,
``cg_to_front``, ``cornering_front``, ``cornering_rear``), with the ``source`` of every
number (presets.py). Everything that needs a vehicle takes this record or one that holds
its fields under the same names:

* :class:`ToleranceInputs`: the vehicle's geometry plus the road and operating point
  (``lane_width``, ``speed``, ``t_cl``), flat, in the form results record them
  (``provenance.parameters.tolerance_inputs``) and ``[certify.tolerance]`` reads them;
  ``ToleranceInputs.of(vehicle, ...)`` and ``Vehicle.inputs(...)`` make one from a vehicle;
* the simulator's :class:`sensopt.sim.vehicle.VehicleParams`: a vehicle driven at a speed
  with a control period;
* the tolerance models (models.py) and the bicycle (bicycle.py).

Every number is checked here, once: each in its physical range (:data:`RANGES`), the
dynamics all given or none, the centre of mass between the axles; a ToleranceInputs also
by :func:`check_inputs` (the lane wider than the vehicle, tol finite and positive).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

import numpy as np

from ..core.errors import SensoptError
from . import defaults as _d

__all__ = ["DYNAMICS", "GEOMETRY", "RANGES", "ToleranceError", "ToleranceInputs", "Vehicle", "VehicleError",
           "check_inputs", "check_range"]


class VehicleError(SensoptError, ValueError):
    """A vehicle, or the way it is driven, that cannot be (one-line message)."""


class ToleranceError(VehicleError):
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

#: the vehicle's own fields that the tolerance inputs hold too, by the same names
GEOMETRY = ("wheelbase", "vehicle_width", "delta_max_deg")
#: the single-track dynamics (the ``dynamic`` tolerance model's and the plant's)
DYNAMICS = ("mass", "yaw_inertia", "cg_to_front", "cornering_front", "cornering_rear")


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


def _real(name: str, v, prefix: str = "") -> None:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ToleranceError(f"{prefix}{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class Vehicle:
    """One vehicle: geometry, steering limit, single-track dynamics where known, sources.

    The dynamics are all given or all None (unknown: the kinematic models need none).
    """

    name: str
    wheelbase: float  # m
    vehicle_width: float  # m, mirrors included
    delta_max_deg: float  # road-wheel steering limit, degrees
    mass: float | None = None  # kg
    yaw_inertia: float | None = None  # kg m^2
    cg_to_front: float | None = None  # m, centre of mass to front axle (a); b = wheelbase - a
    cornering_front: float | None = None  # N/rad, front axle (both tyres)
    cornering_rear: float | None = None  # N/rad, rear axle
    source: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str):
            raise ToleranceError(f"a vehicle's name must be text, got {self.name!r}")
        at = f"vehicle {self.name}: " if self.name else ""
        for k in GEOMETRY:
            _real(k, getattr(self, k), at)
            try:
                check_range(k, getattr(self, k))
            except ToleranceError as exc:
                raise ToleranceError(f"{at}{exc}") from None
        given = [k for k in DYNAMICS if getattr(self, k) is not None]
        if given and len(given) < len(DYNAMICS):
            raise ToleranceError(f"{at}give all of the single-track dynamics ({', '.join(DYNAMICS)}) or none; "
                                 f"missing {', '.join(k for k in DYNAMICS if k not in given)}")
        for k in given:
            v = getattr(self, k)
            _real(k, v, at)
            if not math.isfinite(v) or v <= 0:
                raise ToleranceError(f"{at}{k} must be a positive finite number, got {v!r}")
        if given and self.cg_to_front >= self.wheelbase:
            raise ToleranceError(f"{at}cg_to_front {self.cg_to_front} m must be below the wheelbase "
                                 f"{self.wheelbase} m")

    @property
    def delta_max(self) -> float:
        """The steering limit in radians."""
        return math.radians(self.delta_max_deg)

    @property
    def has_dynamics(self) -> bool:
        return self.mass is not None

    def dynamics(self) -> "Vehicle":
        """This vehicle, checked to have single-track dynamics (ToleranceError if not)."""
        if not self.has_dynamics:
            raise ToleranceError(f"vehicle {self.name or '(unnamed)'} has no single-track dynamics "
                                 f"({', '.join(DYNAMICS)}); use a preset that has them")
        return self

    @property
    def cg_to_rear(self) -> float:
        return self.wheelbase - self.dynamics().cg_to_front

    @property
    def understeer_gradient_deg_per_g(self) -> float:
        """K = (m / L) (b / Cf - a / Cr), in degrees of steer per g of lateral acceleration."""
        k = self.dynamics().mass / self.wheelbase * (self.cg_to_rear / self.cornering_front
                                                     - self.cg_to_front / self.cornering_rear)
        return math.degrees(k * 9.81)

    def inputs(self, lane_width: float = _d.LANE_WIDTH_M, speed: float = _d.SPEED_MS,
               t_cl: float = _d.T_CL_S) -> "ToleranceInputs":
        """The tolerance inputs of this vehicle in a lane at a speed and horizon."""
        return ToleranceInputs.of(self, lane_width, speed, t_cl)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ToleranceInputs:
    """Every number the tolerance depends on: a vehicle's geometry (the :class:`Vehicle`'s
    fields, by their names) in a lane at a speed over a horizon; defaults are the seed
    paper's Tesla Model 3.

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
            _real(name, getattr(self, name))
        check_inputs(self.as_dict())

    @classmethod
    def of(cls, vehicle: Vehicle, lane_width: float = _d.LANE_WIDTH_M, speed: float = _d.SPEED_MS,
           t_cl: float = _d.T_CL_S) -> "ToleranceInputs":
        """``vehicle`` in a lane of ``lane_width`` at ``speed`` over the horizon ``t_cl``."""
        return cls(wheelbase=vehicle.wheelbase, vehicle_width=vehicle.vehicle_width, lane_width=lane_width,
                   speed=speed, t_cl=t_cl, delta_max_deg=vehicle.delta_max_deg)

    @property
    def cte_budget(self) -> float:
        return (self.lane_width - self.vehicle_width) / 2

    @property
    def delta_max(self) -> float:
        return math.radians(self.delta_max_deg)

    def as_dict(self) -> dict:
        return asdict(self)
