"""The nonlinear check: the linear model's worst case replayed through a nonlinear vehicle
integrated by CasADi.

The error model (:mod:`.errormodel`) is the world's loop linearised along the nominal lap.
Here the same loop is closed without linearising the plant: the vehicle (the kinematic
bicycle, or the single-track model with linear tyres, as the study's ``[world.loop]``
says) and the steering actuator (first-order lag, rate limit as a saturation of the wheel
angle's rate) are one ODE, integrated over every tick by CasADi's CVODES with the command
held; the latency queue is kept tick by tick. The policy is the identified one,
``u_k = u0_k + k_e e + k_psi psi + k_l l + d_k`` (displacement from the nominal pose in its
own frame), and ``d`` the worst case's command deviations. The CTE trace is read through
the route's projection and compared with the linear model's, ``cte0 + H d``: what the
linearisation of the vehicle and actuator misses. (The world's own drive of the witness,
renders and network included, is the other check, in :mod:`.cte`.) The vehicle's equations
are :mod:`sensopt.vehicle.bicycle`'s, the ones the world's plant integrates.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..vehicle.bicycle import kinematic_rates, rear_axle_velocity, single_track_rates
from ..vehicle.presets import get_vehicle


@lru_cache(maxsize=8)
def _integrator(model: str, dt: float, speed: float, wheelbase: float, delta_max: float, tau: float,
                rate: float, vehicle: str):
    import casadi as ca

    x = ca.SX.sym("x", 6)  # X, Y, yaw, v_y, r, delta
    target = ca.SX.sym("target")
    X, Y, yaw, vy, r, delta = (x[i] for i in range(6))
    if tau > 0:
        ddelta = (target - delta) / tau
        if math.isfinite(rate):
            ddelta = ca.fmax(-rate, ca.fmin(rate, ddelta))
    else:
        ddelta = 0 * delta
    v = speed
    d = delta if tau > 0 else target
    if model == "kinematic":
        rhs = ca.vertcat(*kinematic_rates(yaw, d, v, wheelbase, ca), 0, 0, ddelta)
    else:
        veh = get_vehicle(vehicle).dynamics()
        a = veh.cg_to_front
        b = veh.wheelbase - a
        dvy, dr = single_track_rates(vy, r, d, v, a, b, veh.mass, veh.yaw_inertia, veh.cornering_front,
                                     veh.cornering_rear)
        rhs = ca.vertcat(*rear_axle_velocity(yaw, vy, r, v, b, ca), r, dvy, dr, ddelta)
    return ca.integrator("tick", "cvodes", {"x": x, "p": target, "ode": rhs}, 0.0, dt,
                         {"abstol": 1e-10, "reltol": 1e-10})


def replay_linear_policy(spec, lap, fb, model, d) -> dict:
    """Close the loop of ``lap`` with the identified policy plus deviations ``d`` (K,) through
    the CasADi vehicle; the CTE trace against the linear model's (see the module note)."""
    loop, params = spec.loop, spec.params
    K = lap.K
    d = np.asarray(d, dtype=np.float64)
    F = _integrator(loop.vehicle_model, loop.dt, params.speed, params.wheelbase, params.delta_max,
                    loop.actuator_tau_s, math.radians(loop.rate_limit_deg_s), loop.vehicle)
    z = np.array([*lap.pose[0], lap.vy[0], lap.r[0], lap.delta[0]], dtype=np.float64)
    queue = list(lap.queue[0])
    cte = [float(lap.route.project(z[:1], z[1:2])[1][0])]
    for k in range(K):
        p0 = lap.pose[k]
        dx, dy = z[0] - p0[0], z[1] - p0[1]
        c, s = math.cos(p0[2]), math.sin(p0[2])
        e, lon = -s * dx + c * dy, c * dx + s * dy
        psi = (z[2] - p0[2] + math.pi) % (2 * math.pi) - math.pi
        u = lap.u[k] + fb.k_e[k] * e + fb.k_psi[k] * psi + fb.k_l[k] * lon + d[k]
        if queue:
            applied = queue.pop(0)
            queue.append(u)
        else:
            applied = u
        target = float(np.clip(applied, -1.0, 1.0)) * params.delta_max
        z = np.asarray(F(x0=z, p=target)["xf"]).reshape(-1)
        if loop.actuator_tau_s == 0:
            z[5] = target
        z[2] = (z[2] + math.pi) % (2 * math.pi) - math.pi
        cte.append(float(lap.route.project(z[:1], z[1:2])[1][0]))
    cte = np.asarray(cte)
    lin = model.response(d)
    return {"worst_cte_m": float(np.abs(cte).max()), "linear_worst_cte_m": float(np.abs(lin).max()),
            "worst_difference_m": float(np.abs(cte - lin).max()),
            "integrator": "casadi cvodes, reltol 1e-10", "vehicle_model": loop.vehicle_model,
            "policy": "identified linear feedback + the worst case's command deviations"}


__all__ = ["replay_linear_policy"]
