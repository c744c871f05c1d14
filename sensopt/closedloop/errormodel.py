"""The closed-loop error model: how a deviation of the steering command moves the car's
cross-track error, tick by tick along a student's clear lap.

Along the nominal lap (:func:`.feedback.nominal_lap`) the world's plant (:class:`.plant.Plant`:
latency queue, lagged and rate-limited actuator, kinematic or linear-tyre vehicle, exactly
the arithmetic of the driven laps) is linearised at every tick by central differences of
its own step, in its full state ``z = [x, y, yaw, v_y, r, delta, queued commands]``:

    dz[k+1] = A_k dz[k] + B_k du[k].

The policy closes the loop through its identified feedback (:mod:`.feedback`, fitted on
offset renders), ``du[k] = k_e,k e_k + k_psi,k psi_k + k_l,k l_k + d_k``, where (e, psi, l)
is the lateral, heading and longitudinal displacement from the nominal pose in its own
frame, and ``d_k = D_k(s_k)`` is the disturbance: the change of the command that the
condition causes at tick k. The cross-track error is read through the route's projection,
``CTE_k = cte0_k + c_k dz[k]`` (``c_k`` by central differences of the projection). So

    CTE_k = cte0_k + sum_{j < k} H[k, j] d_j,

with the impulse response ``H`` of the linear time-varying closed loop. ``dz[0] = 0``: the
disturbed lap starts where the clear one does.

This is a model: linear, with fitted gains, and with the disturbance taken at the nominal
pose (the frame at the displaced pose differs from it by the offset; that cross term is
neglected). :func:`validate` drives the world with constant and stepped steering biases and
reports how far the model's CTE trace is from the driven one.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..sim.laps import LAP_OFFSETS, drive, start_states
from .feedback import Feedback, NominalLap, _response
from ..sim.plant import Plant, PlantState
from ..sim.vehicle import cte_budget


def _pack(st: PlantState) -> np.ndarray:
    return np.column_stack([st.pose, st.vy, st.r, st.delta, st.queue])


def _unpack(z: np.ndarray, latency: int) -> PlantState:
    return PlantState(z[:, :3].copy(), z[:, 3].copy(), z[:, 4].copy(), z[:, 5].copy(),
                      z[:, 6:6 + latency].copy())


def _wrap(a):
    return np.mod(a + math.pi, 2 * math.pi) - math.pi


# central-difference steps: x, y (m), yaw (rad), v_y (m/s), r (rad/s), delta (rad), queue and
# command (network units)
_EPS = (1e-4, 1e-4, 1e-6, 1e-5, 1e-6, 1e-7)
_EPS_U = 1e-6


def linearize(plant: Plant, lap: NominalLap):
    """(A (K, n, n), B (K, n)) of the plant's step at every tick of ``lap``."""
    L = plant.loop.latency_ticks
    n = 6 + L
    K = lap.K
    z0 = _pack(lap.state(np.arange(K)))
    eps = np.array(_EPS + (_EPS_U,) * L + (_EPS_U,))
    rows, us = [], []
    for i in range(n + 1):
        for sgn in (1.0, -1.0):
            z = z0.copy()
            u = lap.u.copy()
            if i < n:
                z[:, i] += sgn * eps[i]
            else:
                u += sgn * eps[i]
            rows.append(z)
            us.append(u)
    Z = np.concatenate(rows)
    U = np.concatenate(us)
    out = _pack(plant.step(_unpack(Z, L), U)).reshape(n + 1, 2, K, n)
    diff = out[:, 0] - out[:, 1]
    diff[..., 2] = _wrap(diff[..., 2])
    J = diff / (2 * eps)[:, None, None]  # (n + 1, K, n): d z' / d (input i)
    A = np.transpose(J[:n], (1, 2, 0))  # (K, n, n): A[k, row, col]
    B = J[n]  # (K, n)
    return A, B


def cte_gradient(route, pose: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """d CTE / d (x, y) at every pose (N, 2), by central differences of the projection."""
    g = np.empty((pose.shape[0], 2))
    for i in range(2):
        p, m = pose[:, :2].copy(), pose[:, :2].copy()
        p[:, i] += h
        m[:, i] -= h
        g[:, i] = (route.project(p[:, 0], p[:, 1])[1] - route.project(m[:, 0], m[:, 1])[1]) / (2 * h)
    return g


@dataclass(frozen=True)
class ErrorModel:
    """The linear closed-loop CTE model of one direction's nominal lap.

    ``H[k, j]`` (K + 1, K): metres of CTE at tick k per network unit of command deviation at
    tick j (zero for j >= k); ``cte0`` the nominal lap's CTE; ``station`` its stations on the
    direction's loop (the tour station is ``tour_offset + station``)."""

    direction: str
    tour_offset: float
    dt: float
    H: np.ndarray
    cte0: np.ndarray
    station: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def K(self) -> int:
        return int(self.H.shape[1])

    def response(self, d) -> np.ndarray:
        """The model's CTE trace (K + 1,) under command deviations ``d`` (K,) or (N, K)."""
        d = np.asarray(d, dtype=np.float64)
        return self.cte0 + d @ self.H.T

    def constant_gain(self) -> np.ndarray:
        """CTE change per unit constant bias at every tick: H @ 1."""
        return self.H.sum(axis=1)

    def critical_bias(self, budget: float) -> dict:
        """The smallest constant bias of each sign whose model CTE leaves [-budget, budget]."""
        g = self.constant_gain()
        out = {}
        for name, sg in (("+", 1.0), ("-", -1.0)):
            r = sg * g
            with np.errstate(divide="ignore", invalid="ignore"):
                up = np.where(r > 0, (budget - self.cte0) / r, np.inf)
                dn = np.where(r < 0, (-budget - self.cte0) / r, np.inf)
            b = float(np.min(np.concatenate([up, dn])))
            out[name] = b if math.isfinite(b) and b > 0 else None
        return out


def closed_loop(spec, lap: NominalLap, fb: Feedback):
    """(Acl (K, n, n), B (K, n), c (K + 1, n)): the linearised plant along ``lap`` closed by the
    feedback ``fb``, its command input, and the CTE's gradient in the state at every tick."""
    plant = Plant(spec.loop, spec.params)
    A, B = linearize(plant, lap)
    K, n = B.shape
    yaw = lap.pose[:K, 2]
    Kfb = np.zeros((K, n))
    Kfb[:, 0] = -fb.k_e * np.sin(yaw) + fb.k_l * np.cos(yaw)
    Kfb[:, 1] = fb.k_e * np.cos(yaw) + fb.k_l * np.sin(yaw)
    Kfb[:, 2] = fb.k_psi
    Acl = A + B[:, :, None] * Kfb[:, None, :]
    c = np.zeros((K + 1, n))
    c[:, :2] = cte_gradient(lap.route, lap.pose)
    return Acl, B, c


def error_model(spec, lap: NominalLap, fb: Feedback) -> ErrorModel:
    """The LTV closed loop of ``lap`` under its feedback ``fb``, and its impulse response."""
    t0 = time.perf_counter()
    Acl, B, c = closed_loop(spec, lap, fb)
    K, n = B.shape
    H = np.zeros((K + 1, K))
    X = np.zeros((n, K))
    for k in range(K):
        X = Acl[k] @ X
        X[:, k] += B[k]
        H[k + 1] = c[k + 1] @ X
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl)), axis=1).max())
    info = {"state": ["x", "y", "yaw", "vy", "r", "delta"] + [f"queue{i}" for i in range(n - 6)],
            "max_abs_eigenvalue": rho, "seconds": time.perf_counter() - t0,
            "feedback": fb.summary()}
    return ErrorModel(lap.direction, lap.tour_offset, spec.loop.dt, H, lap.cte.copy(),
                      lap.station.copy(), info)


# ------------------------------------------------------------------------------ validation


def drive_bias(spec, policy, lap: NominalLap, biases) -> list:
    """Drive the policy's clear centre-start lap of ``lap``'s direction once per row of
    ``biases`` (N, K): row i's entry k is added to the command of tick k (0 after K).
    ``policy``: a float64 Network (clear renders) or a ``respond(poses)`` function.
    Returns the CTE traces (one array per row)."""
    b = np.atleast_2d(np.asarray(biases, dtype=np.float64))
    respond = _response(spec, policy, lap.route)
    tick = [0]

    def policy_(states, active_index):
        u = respond(states)
        k = tick[0]
        tick[0] += 1
        return u + (b[active_index, k] if k < b.shape[1] else 0.0)

    s0 = start_states(lap.route, [LAP_OFFSETS[1]] * b.shape[0])
    laps = drive(lap.route, policy_, s0, spec.params, budget=cte_budget(params=spec.params),
                 loop=spec.loop)
    return [np.asarray(r.cte) for r in laps]


def validate(spec, net, lap: NominalLap, model: ErrorModel, levels=(0.25, 0.5)) -> dict:
    """Driven laps with constant and stepped biases against the model's CTE traces.

    Each level is a fraction of the model's smallest critical constant bias (so the laps
    stay in the lane and the comparison covers the lap); every level is driven with both
    signs as a constant bias and as a step at mid-lap. Returns the worst |model - world|
    (m) and the worst relative to the largest modelled CTE change, per bias."""
    budget = cte_budget(params=spec.params)
    crit = [b for b in model.critical_bias(budget).values() if b]
    base = min(crit) if crit else 0.01
    K = model.K
    rows, names = [], []
    for lv in levels:
        for sg in (1.0, -1.0):
            b = sg * lv * base
            rows.append(np.full(K, b))
            names.append(f"constant {b:+.5f}")
            step = np.zeros(K)
            step[K // 2:] = b
            rows.append(step)
            names.append(f"step {b:+.5f} from tick {K // 2}")
    rows = np.array(rows)
    traces = drive_bias(spec, net, lap, rows)
    out = []
    for name, d, world in zip(names, rows, traces):
        pred = model.response(d)
        m = min(len(pred), len(world))
        err = np.abs(pred[:m] - world[:m])
        change = np.abs(pred[:m] - model.cte0[:m])
        out.append({"bias": name, "ticks": int(m), "worst_error_m": float(err.max()),
                    "largest_change_m": float(change.max()),
                    "relative_error": float(err.max() / max(change.max(), 1e-12)),
                    "world_worst_cte_m": float(np.abs(world).max()),
                    "model_worst_cte_m": float(np.abs(pred[:m]).max())})
    return {"direction": model.direction, "critical_bias": model.critical_bias(budget),
            "laps": out, "worst_error_m": max(r["worst_error_m"] for r in out),
            "worst_relative_error": max(r["relative_error"] for r in out),
            "lap_worst_error_m": lap_worst_error(out)}


def lap_worst_error(laps: list) -> float:
    """max over validation laps of |model's worst |CTE| - driven worst |CTE||: how well the
    model predicts the quantity the verdict reads (the tick-by-tick error is larger: a
    camera policy's lap wanders by tenths of a metre under a tiny bias, mostly where the
    CTE is small)."""
    return max(abs(r["model_worst_cte_m"] - r["world_worst_cte_m"]) for r in laps)


__all__ = ["ErrorModel", "closed_loop", "cte_gradient", "drive_bias", "error_model", "linearize", "validate"]
