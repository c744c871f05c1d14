"""What a steering command goes through between the network and the road.

A camera-driven car does not steer the instant it sees: the frame is exposed, read out and
run through the network, the command waits on the bus, and a steering actuator with its
own lag and rate limit turns the road wheels, which act on the car through its tyres. The
plant is that chain, ticked at the control rate:

1. **latency**: the command computed from the frame of tick k is applied from tick
   k + ``latency_ticks`` (a queue per lap; it starts filled with zero commands);
2. **actuator**: the road-wheel angle follows the held target ``clip(u + bias, -1, 1) *
   delta_max`` as a first-order lag with time constant ``actuator_tau_s``, its rate limited
   to ``rate_limit_deg_s``; integrated on ``substeps`` equal sub-intervals of each tick, on
   each of which the lag is exact (``delta += (target - delta) (1 - exp(-h / tau))``) and the
   rate limit caps the change at ``rate * h``;
3. **vehicle**: ``kinematic``, the exact kinematic bicycle of :mod:`.vehicle` on each
   sub-interval (the wheel angle held there), or ``dynamic``, a single-track model with
   linear tyres (mass, yaw inertia, centre of mass and axle cornering stiffnesses of a
   :mod:`sensopt.vehicle` preset) at constant speed, the rates of
   :mod:`sensopt.vehicle.bicycle` integrated by classical Runge-Kutta on each sub-interval.

The pose the camera and the lane see is always the rear-axle centre ``[x, y, yaw]``; the
dynamic model carries the lateral velocity of the centre of mass and the yaw rate besides.
``LoopSpec.ideal()`` (no latency, an ideal actuator, the kinematic bicycle, one sub-step)
is the loop before this module existed, and steps bit for bit like :func:`.vehicle.step`.
The defaults and their sources are in ``docs/closedloop.md``.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..vehicle.bicycle import rear_axle_velocity, single_track_rates
from ..vehicle.presets import get_vehicle
from ..vehicle.record import ToleranceError
from .vehicle import VehicleError, VehicleParams, step as kinematic_step, wrap_angle

VEHICLE_MODELS = ("kinematic", "dynamic")


def _number(name, v, low=0.0, inclusive=True, integer=False):
    ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    if ok and integer:
        ok = float(v).is_integer()
    if ok:
        ok = v >= low if inclusive else v > low
    if not ok:
        what = "a whole number" if integer else "a finite number"
        rel = ">=" if inclusive else ">"
        raise VehicleError(f"loop {name} must be {what} {rel} {low:g}, got {v!r}")
    return int(v) if integer else float(v)


@dataclass(frozen=True)
class LoopSpec:
    """The closed loop's timing, actuator and vehicle model (a study's ``[world.loop]``)."""

    rate_hz: float = 5.0  # control rate (the seed paper's 5 Hz)
    latency_ticks: int = 1  # camera-to-command latency, in control ticks
    actuator_tau_s: float = 0.1  # first-order steering lag; 0: ideal
    rate_limit_deg_s: float = 20.8  # road-wheel rate limit; inf: none
    vehicle_model: str = "dynamic"  # kinematic or dynamic (linear tyres)
    vehicle: str = "tesla_model_3"  # the sensopt.vehicle preset whose dynamics are used
    substeps: int = 10  # integration sub-intervals per tick

    def __post_init__(self):
        _number("rate_hz", self.rate_hz, 0.0, inclusive=False)
        _number("latency_ticks", self.latency_ticks, 0, integer=True)
        _number("actuator_tau_s", self.actuator_tau_s, 0.0)
        if not (isinstance(self.rate_limit_deg_s, numbers.Real) and self.rate_limit_deg_s > 0
                and not isinstance(self.rate_limit_deg_s, bool)):
            raise VehicleError(f"loop rate_limit_deg_s must be a positive number (inf: no "
                               f"limit), got {self.rate_limit_deg_s!r}")
        _number("substeps", self.substeps, 1, integer=True)
        if self.vehicle_model not in VEHICLE_MODELS:
            raise VehicleError(f"loop vehicle_model must be one of {', '.join(VEHICLE_MODELS)}, "
                               f"got {self.vehicle_model!r}")
        self.dynamics()  # the preset must exist
        object.__setattr__(self, "latency_ticks", int(self.latency_ticks))
        object.__setattr__(self, "substeps", int(self.substeps))

    @staticmethod
    def ideal(rate_hz: float = 5.0) -> "LoopSpec":
        """No latency, an ideal actuator, the kinematic bicycle: the loop of the first
        world studies."""
        return LoopSpec(rate_hz, 0, 0.0, math.inf, "kinematic", substeps=1)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def dynamics(self):
        """The :mod:`sensopt.vehicle` preset whose single-track dynamics the loop uses."""
        try:
            return get_vehicle(self.vehicle)
        except ToleranceError as exc:
            raise VehicleError(f"loop vehicle: {exc}") from None

    def params(self, base: VehicleParams = VehicleParams()) -> VehicleParams:
        """The vehicle parameters at this loop's control period."""
        return replace(base, dt=self.dt)

    def as_dict(self) -> dict:
        d = asdict(self)
        if math.isinf(d["rate_limit_deg_s"]):
            d["rate_limit_deg_s"] = "inf"
        return d

    @staticmethod
    def from_dict(d: dict | None) -> "LoopSpec":
        d = dict(d or {})
        if d.get("rate_limit_deg_s") == "inf":
            d["rate_limit_deg_s"] = math.inf
        known = set(LoopSpec.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise VehicleError(f"unknown [world.loop] keys {', '.join(unknown)} "
                               f"(known: {', '.join(sorted(known))})")
        return LoopSpec(**d)


@dataclass
class PlantState:
    """Per lap: rear-axle pose (N, 3), centre-of-mass lateral velocity and yaw rate (N,),
    road-wheel angle (N,) rad, and the queue of commands not yet applied (N, latency)."""

    pose: np.ndarray
    vy: np.ndarray
    r: np.ndarray
    delta: np.ndarray
    queue: np.ndarray

    def take(self, idx) -> "PlantState":
        return PlantState(self.pose[idx].copy(), self.vy[idx].copy(), self.r[idx].copy(),
                          self.delta[idx].copy(), self.queue[idx].copy())

    def put(self, idx, other: "PlantState") -> None:
        self.pose[idx], self.vy[idx], self.r[idx] = other.pose, other.vy, other.r
        self.delta[idx], self.queue[idx] = other.delta, other.queue


class Plant:
    """Steps :class:`PlantState` one control tick under network commands."""

    def __init__(self, loop: LoopSpec = LoopSpec(), params: VehicleParams = VehicleParams()):
        if abs(params.dt - loop.dt) > 1e-12:
            raise VehicleError(f"the vehicle's control period {params.dt} s is not the loop's "
                               f"1 / {loop.rate_hz} Hz = {loop.dt} s")
        self.loop = loop
        self.params = params
        self.h = self.params.dt / loop.substeps
        self._sub = replace(self.params, dt=self.h)  # the kinematic step on one sub-interval
        if loop.vehicle_model == "dynamic":
            v = loop.dynamics()
            self.veh = v
            a, b = v.cg_to_front, v.wheelbase - v.cg_to_front
            if abs(v.wheelbase - self.params.wheelbase) > 1e-9:
                # the geometry the camera and the budget use must be the dynamics' own
                raise VehicleError(f"loop vehicle {v.name}: wheelbase {v.wheelbase} m differs "
                                   f"from the world vehicle's {self.params.wheelbase} m")
            self.a, self.b = a, b

    def start(self, poses) -> PlantState:
        p = np.array(poses, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise VehicleError(f"poses must have shape (N, 3), got {p.shape}")
        n = p.shape[0]
        z = np.zeros(n)
        return PlantState(p, z.copy(), z.copy(), z.copy(), np.zeros((n, self.loop.latency_ticks)))

    def step(self, st: PlantState, steer, bias=0.0) -> PlantState:
        """One tick: the command enters the queue, the oldest one drives the actuator."""
        n = st.pose.shape[0]
        u = np.asarray(steer, dtype=np.float64)
        b = np.broadcast_to(np.asarray(bias, dtype=np.float64), (n,))
        if u.shape not in ((n,), ()):
            raise VehicleError(f"steer must have shape ({n},), got {u.shape}")
        cmd = np.broadcast_to(u, (n,)) + b
        if not np.all(np.isfinite(cmd)):
            raise VehicleError("steer + bias must be finite")
        L = self.loop.latency_ticks
        if L:
            applied = st.queue[:, 0].copy()
            queue = np.concatenate([st.queue[:, 1:], cmd[:, None]], axis=1)
        else:
            applied, queue = cmd, st.queue
        lp = self.loop
        if lp.actuator_tau_s == 0 and math.isinf(lp.rate_limit_deg_s) and lp.vehicle_model == "kinematic" \
                and lp.substeps == 1:  # the ideal loop: exactly the kinematic step
            target = np.clip(applied, -1.0, 1.0) * self.params.delta_max
            pose = kinematic_step(st.pose, applied, self.params)
            return PlantState(pose, st.vy.copy(), st.r.copy(), target, queue)
        target = np.clip(applied, -1.0, 1.0) * self.params.delta_max
        pose, vy, r, delta = st.pose.copy(), st.vy.copy(), st.r.copy(), st.delta.copy()
        keep = 1.0 - math.exp(-self.h / lp.actuator_tau_s) if lp.actuator_tau_s > 0 else 1.0
        cap = math.radians(lp.rate_limit_deg_s) * self.h
        for _ in range(lp.substeps):
            delta = delta + np.clip((target - delta) * keep, -cap, cap)
            if lp.vehicle_model == "kinematic":
                # the kinematic step takes network units; delta is within the limit here
                pose = kinematic_step(pose, delta / self.params.delta_max, self._sub)
            else:
                pose, vy, r = self._dynamic(pose, vy, r, delta)
        return PlantState(pose, vy, r, delta, queue)

    def ahead(self, st: PlantState) -> PlantState:
        """The state when a command issued now takes effect: the queued commands played
        out (``latency_ticks`` ticks); ``st`` itself without latency."""
        for _ in range(self.loop.latency_ticks):
            st = self.step(st, np.zeros(st.pose.shape[0]))
        return st

    def _deriv(self, yaw, vy, r, delta):
        v, veh, a, b = self.params.speed, self.veh, self.a, self.b
        dvy, dr = single_track_rates(vy, r, delta, v, a, b, veh.mass, veh.yaw_inertia, veh.cornering_front,
                                     veh.cornering_rear)
        dx, dy = rear_axle_velocity(yaw, vy, r, v, b)
        return dx, dy, r, dvy, dr

    def _dynamic(self, pose, vy, r, delta):
        h = self.h
        x0 = (pose[:, 0], pose[:, 1], pose[:, 2], vy, r)

        def f(x):
            return self._deriv(x[2], x[3], x[4], delta)

        k1 = f(x0)
        k2 = f(tuple(x + 0.5 * h * k for x, k in zip(x0, k1)))
        k3 = f(tuple(x + 0.5 * h * k for x, k in zip(x0, k2)))
        k4 = f(tuple(x + h * k for x, k in zip(x0, k3)))
        nx = [x + h / 6.0 * (a + 2 * b + 2 * c + d) for x, a, b, c, d in zip(x0, k1, k2, k3, k4)]
        out = np.stack([nx[0], nx[1], wrap_angle(nx[2])], axis=1)
        return out, nx[3], nx[4]


__all__ = ["LoopSpec", "Plant", "PlantState", "VEHICLE_MODELS"]
