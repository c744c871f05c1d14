"""The vehicle: a kinematic bicycle at constant speed, integrated exactly over each tick.

State ``[x, y, yaw]`` is the rear-axle centre (m) and the heading (rad, wrapped to
[-pi, pi)). Steering comes in network units, a fraction of the steering limit
``delta_max_deg``: the front-wheel angle is ``delta = clip(steer + bias, -1, 1) * delta_max``.
The command issued at a tick is held over the interval ``dt`` that starts at that tick
(zero-order hold, no extra delay). With ``delta`` constant the rear axle moves on a circle of
curvature ``k = tan(delta) / L`` (yaw rate ``v k``), so one tick is exact:

    dpsi  = v dt k
    chord = v dt * sin(dpsi / 2) / (dpsi / 2)          (-> v dt as dpsi -> 0)
    (x, y) += chord * (cos(yaw + dpsi / 2), sin(yaw + dpsi / 2))

which is a straight line at ``delta = 0`` and has no division by ``tan(delta)`` anywhere.
Defaults are the seed paper's Tesla Model 3 at 20 mph with a 5 Hz controller. The vehicle
is the one record of :mod:`sensopt.vehicle` (its errors too: :class:`VehicleError`).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..vehicle import defaults as _d
from ..vehicle.presets import NOMINAL
from ..vehicle.record import Vehicle, VehicleError
from .roads import LANE_WIDTH


@dataclass(frozen=True)
class VehicleParams:
    """A :class:`~sensopt.vehicle.Vehicle` driven at a constant ``speed`` (m/s) under a
    controller of period ``dt`` (s): what the simulator steps. The vehicle's numbers are the
    record's own (``params.vehicle``); its geometry reads through, by the same names."""

    vehicle: Vehicle = NOMINAL
    speed: float = _d.SPEED_MS  # m/s
    dt: float = 0.2  # s, control period

    def __post_init__(self):
        if not isinstance(self.vehicle, Vehicle):
            raise VehicleError(f"vehicle must be a sensopt.vehicle.Vehicle, got {type(self.vehicle).__name__}")
        for name in ("speed", "dt"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
                raise VehicleError(f"{name} must be a positive finite number, got {v!r}")

    @property
    def wheelbase(self) -> float:
        return self.vehicle.wheelbase

    @property
    def vehicle_width(self) -> float:
        return self.vehicle.vehicle_width

    @property
    def delta_max_deg(self) -> float:
        return self.vehicle.delta_max_deg

    @property
    def delta_max(self) -> float:
        """The steering limit in radians."""
        return self.vehicle.delta_max

    @property
    def step_length(self) -> float:
        """Distance travelled per tick, m."""
        return self.speed * self.dt

    def as_dict(self) -> dict:
        """The numbers a world record writes (calibration's ``params``), in the form it has
        always had."""
        return {"wheelbase": self.wheelbase, "width": self.vehicle_width, "speed": self.speed, "dt": self.dt,
                "delta_max_deg": self.delta_max_deg}


def _sinc(a: np.ndarray) -> np.ndarray:
    """sin(a) / a, with its Taylor series near 0 (exact to rounding for |a| < 1e-4)."""
    small = np.abs(a) < 1e-4
    safe = np.where(small, 1.0, a)
    a2 = a * a
    return np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, np.sin(safe) / safe)


def wrap_angle(a):
    """Angles wrapped to [-pi, pi)."""
    return np.mod(np.asarray(a, dtype=np.float64) + math.pi, 2 * math.pi) - math.pi


def step(states, steer, params: VehicleParams = VehicleParams(), bias=0.0) -> np.ndarray:
    """Advance ``states`` (N, 3) ``[x, y, yaw]`` by one tick under ``steer`` (N,) network units.

    ``bias`` (a scalar or an (N,) array, network units) is added to the command before the
    clip to [-1, 1]. Returns a new (N, 3) float64 array; the input is not modified.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise VehicleError(f"states must have shape (N, 3), got {s.shape}")
    n = s.shape[0]
    u = np.asarray(steer, dtype=np.float64)
    if u.shape not in ((n,), ()):
        raise VehicleError(f"steer must have shape ({n},), got {u.shape}")
    b = np.asarray(bias, dtype=np.float64)
    if b.shape not in ((n,), ()):
        raise VehicleError(f"bias must be a scalar or have shape ({n},), got {b.shape}")
    cmd = u + b
    if not np.all(np.isfinite(cmd)):
        raise VehicleError("steer + bias must be finite")
    if not np.all(np.isfinite(s)):
        raise VehicleError("states must be finite")
    delta = np.clip(cmd, -1.0, 1.0) * params.delta_max
    dist = params.step_length
    dpsi = np.broadcast_to(dist * np.tan(delta) / params.wheelbase, (n,))
    chord = dist * _sinc(0.5 * dpsi)
    mid = s[:, 2] + 0.5 * dpsi
    out = np.empty_like(s)
    out[:, 0] = s[:, 0] + chord * np.cos(mid)
    out[:, 1] = s[:, 1] + chord * np.sin(mid)
    out[:, 2] = wrap_angle(s[:, 2] + dpsi)
    return out


def cte_budget(lane_width: float = LANE_WIDTH, params: VehicleParams = VehicleParams()) -> float:
    """The cross-track error that keeps the vehicle inside its lane: (lane - width) / 2, m."""
    if isinstance(lane_width, bool) or not isinstance(lane_width, numbers.Real) or not math.isfinite(lane_width):
        raise VehicleError(f"lane_width must be a finite number, got {lane_width!r}")
    if lane_width <= params.vehicle_width:
        raise VehicleError(f"lane_width {lane_width} m must exceed the vehicle width {params.vehicle_width} m")
    return (lane_width - params.vehicle_width) / 2
