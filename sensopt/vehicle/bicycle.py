"""The bicycle: the kinematic and the single-track (linear-tyre) vehicle models, written once.

Plain arithmetic on numbers, numpy arrays or CasADi symbols: ``xp`` is the module whose
``sin``, ``cos`` and ``tan`` apply (numpy, the default, or casadi). One formula serves

* the simulator's plant (:mod:`sensopt.sim.plant`: numpy, classical Runge-Kutta),
* the closed loop's nonlinear check (:mod:`sensopt.closedloop.nonlinear`: CasADi's CVODES),
* the tolerance models (:mod:`.models`: CasADi, the kinematic circle in closed form and
  the single-track model's linear part by its matrix exponential, :func:`single_track_matrix`,
  which is the exact linearisation of :func:`single_track_rates`).

The pose is the rear-axle centre ``(x, y, yaw)``; the single-track model carries the
lateral velocity of the centre of mass ``v_y`` (body frame) and the yaw rate ``r``
besides; the input is the road-wheel angle ``delta`` (rad) and the forward speed ``v`` is
constant. ``a`` and ``b`` are the distances from the centre of mass to the front and the
rear axle (a + b = wheelbase). :func:`sensopt.sim.vehicle.step` is the kinematic bicycle
integrated exactly over a tick with ``delta`` held.
"""
from __future__ import annotations

import numpy as np

__all__ = ["kinematic_offset", "kinematic_rates", "rear_axle_velocity", "single_track_matrix",
           "single_track_rates"]


def kinematic_rates(yaw, delta, v, wheelbase, xp=np):
    """``(x', y', yaw')`` of the kinematic bicycle about the rear axle."""
    return v * xp.cos(yaw), v * xp.sin(yaw), v * xp.tan(delta) / wheelbase


def kinematic_offset(delta, v, t, wheelbase, xp=np):
    """The lateral offset after ``t`` of the kinematic bicycle started straight on the lane
    centre with ``delta`` held: ``(1 - cos theta) / kappa`` with ``kappa = tan(delta) / L``
    and ``theta = v kappa t``, written ``2 sin(theta / 2)^2 / kappa`` (no cancellation)."""
    kappa = xp.tan(delta) / wheelbase
    theta = v * kappa * t
    return 2 * xp.sin(theta / 2) ** 2 / kappa


def single_track_rates(vy, r, delta, v, a, b, mass, yaw_inertia, cornering_front, cornering_rear):
    """``(v_y', r')`` of the single-track model with linear tyres: the axle forces
    ``Cf (delta - (v_y + a r) / v)`` and ``-Cr (v_y - b r) / v``, then
    ``m (v_y' + v r) = F_f + F_r`` and ``Iz r' = a F_f - b F_r``."""
    fyf = cornering_front * (delta - (vy + a * r) / v)
    fyr = cornering_rear * (-(vy - b * r) / v)
    dvy = (fyf + fyr) / mass - v * r
    dr = (a * fyf - b * fyr) / yaw_inertia
    return dvy, dr


def rear_axle_velocity(yaw, vy, r, v, b, xp=np):
    """``(x', y')`` of the rear axle of the single-track model (its lateral velocity in the
    body frame is ``v_y - b r``)."""
    lat = vy - b * r
    c, s = xp.cos(yaw), xp.sin(yaw)
    return v * c - lat * s, v * s + lat * c


def single_track_matrix(v, a, b, mass, yaw_inertia, cornering_front, cornering_rear):
    """The rows ``d(v_y', r') / d(v_y, r, delta)`` of :func:`single_track_rates` (which is
    linear in all three): ``((A_vy_vy, A_vy_r, B_vy), (A_r_vy, A_r_r, B_r))``."""
    cf, cr = cornering_front, cornering_rear
    return ((-(cf + cr) / (mass * v), -(a * cf - b * cr) / (mass * v) - v, cf / mass),
            (-(a * cf - b * cr) / (yaw_inertia * v), -(a * a * cf + b * b * cr) / (yaw_inertia * v),
             a * cf / yaw_inertia))
