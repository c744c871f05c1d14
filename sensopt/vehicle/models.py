"""Tolerance models: tol (network units) and its derivatives for every parameter.

``tol`` is the constant steering error e (a fraction of the steering limit delta_max) that,
held from a straight start on the lane centre at speed v, puts the car's lateral offset at
the CTE budget B = (lane_width - vehicle_width) / 2 after the closed-loop horizon T_cl.

* ``linear``: the seed paper's closed form, 2 L B / (v^2 T^2 delta_max) (the linearised
  kinematic bicycle).
* ``kinematic``: the nonlinear kinematic bicycle about the rear axle with a constant
  road-wheel angle delta = e delta_max: y(T) = (L / tan delta)(1 - cos(v tan(delta) T / L)).
  tol solves y(T_cl) = B (``casadi.rootfinder``, Newton, from the linear value). No solution
  (the circle turns back before reaching B, or e would exceed 1) is a ToleranceError.
* ``dynamic``: the single-track model with linear tyres at constant forward speed
  (states v_y, r, psi, y; m (v_y' + v r) = Cf af + Cr ar, Iz r' = a Cf af - b Cr ar,
  af = delta - (v_y + a r) / v, ar = -(v_y - b r) / v, psi' = r,
  y' = v sin psi + v_y cos psi), from rest laterally over [0, T_cl]. The offset is read at
  the rear axle, y - b sin psi, the kinematic model's reference point, so that stiff tyres
  give back the kinematic model. tol solves y_rear(T_cl) = B by ``casadi.rootfinder``.

  Integration: (v_y, r, psi) and the integrals of psi and v_y are linear with constant
  input, so they are propagated exactly by the matrix exponential of the augmented system
  (Taylor series with scaling and squaring on Phi - I, CasADi SX), on ``nq`` equal steps;
  the nonlinear part of y, the integral of v (sin psi - psi) + v_y (cos psi - 1), is
  added by Simpson's rule on those nodes. This is stiff-proof (low speeds, stiff tyres)
  and tol changes by < 1e-9 relative when nq doubles from the default 128
  (tests/test_vehicle_models.py). The vehicle's dynamics come from the ``vehicle`` preset
  (default tesla_model_3); wheelbase, width and delta_max from ``inputs``, the centre of
  mass scaled with the wheelbase (a' = a L' / L_vehicle).

Derivatives (``TolResult.grad``) are CasADi AD: for the root-found models through the
rootfinder's implicit-function jacobian. Built functions are cached per model, so a call
costs 0.1-1 ms after the first (which builds them, up to ~0.1 s).

Also: ``tolerance_grid`` (vectorised over arrays of parameters with ``Function.map``),
``horizon_for`` (the T_cl at which tol equals a value) and ``speed_for`` (the highest
speed at which tol is at least a value).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from .bicycle import kinematic_offset, single_track_matrix
from .defaults import TOLERANCE_MODELS
from .inputs import RANGES, ToleranceError, ToleranceInputs, check_inputs, linear_tolerance
from .presets import get_vehicle
from .record import DYNAMICS, Vehicle

MODELS = TOLERANCE_MODELS
PARAMETERS = tuple(f.name for f in fields(ToleranceInputs))
DYNAMIC_PARAMETERS = DYNAMICS
DEFAULT_VEHICLE = "tesla_model_3"
DEFAULT_NQ = 128  # integration steps of the dynamic model
MIN_HORIZON_S, MAX_HORIZON_S = RANGES["t_cl"][:2]  # the horizons a ToleranceInputs may hold

# the parameter vector every built function takes
_P = PARAMETERS + DYNAMIC_PARAMETERS + ("wheelbase_ref",)
_IDX = {k: i for i, k in enumerate(_P)}
_NP = len(_P)

_RES_TOL = 1e-10  # |y / B - 1| accepted at a returned root
_NEWTON = {"abstol": 1e-14, "abstolStep": 1e-15, "max_iter": 60, "error_on_fail": False}

# the kinematic offset at fixed T, as a function of the heading theta = v tan(delta) T / L,
# is v T (1 - cos theta) / theta: largest where tan(theta / 2) = theta
_x = 1.1
for _ in range(50):
    _x -= (math.tan(_x) - 2 * _x) / (1 / math.cos(_x) ** 2 - 2)
THETA_PEAK = 2 * _x  # 2.3311 rad, 133.6 deg
del _x


@dataclass(frozen=True)
class TolResult:
    model: str
    tol: float
    grad: dict = field(default_factory=dict)  # parameter -> d tol / d parameter
    inputs: ToleranceInputs | None = None
    vehicle: str = ""


@dataclass(frozen=True)
class GridResult:
    """tol over a broadcast grid of parameters; NaN where no tolerance exists."""
    model: str
    tol: np.ndarray
    grad: dict = field(default_factory=dict)  # parameter -> array of d tol / d parameter
    vehicle: str = ""
    swept: tuple = ()


# ----------------------------------------------------------------------------- expressions


def _unpack(p):
    return {k: p[i] for i, k in enumerate(_P)}


def _budget(q):
    return (q["lane_width"] - q["vehicle_width"]) / 2


def _delta_max(q):
    return q["delta_max_deg"] * (math.pi / 180)


def _linear_expr(q):
    return 2 * q["wheelbase"] * _budget(q) / (q["speed"] ** 2 * q["t_cl"] ** 2 * _delta_max(q))


def _kinematic_offset(e, q, T=None, v=None):
    T = q["t_cl"] if T is None else T
    v = q["speed"] if v is None else v
    return kinematic_offset(e * _delta_max(q), v, T, q["wheelbase"], ca)


def _expm1(X, squarings=16, order=12):
    """exp(X) - I by Taylor series with scaling and squaring, kept as exp - I throughout
    (F <- 2 F + F F), so a small step loses no digits."""
    n = X.shape[0]
    Y = X / 2 ** squarings
    eye = ca.SX.eye(n)
    F = eye + Y / order
    for k in range(order - 1, 1, -1):
        F = eye + ca.mtimes(Y, F) / k
    F = ca.mtimes(Y, F)
    for _ in range(squarings):
        F = 2 * F + ca.mtimes(F, F)
    return F


def _dynamic_system(q, v=None):
    """The augmented linear system z' = A z, z = [v_y, r, psi, int psi, int v_y, delta]."""
    v = q["speed"] if v is None else v
    L = q["wheelbase"]
    a = q["cg_to_front"] * L / q["wheelbase_ref"]
    b = L - a
    A = ca.SX.zeros(6, 6)  # the single-track rates' linear part, then the integrals
    (A[0, 0], A[0, 1], A[0, 5]), (A[1, 0], A[1, 1], A[1, 5]) = single_track_matrix(
        v, a, b, q["mass"], q["yaw_inertia"], q["cornering_front"], q["cornering_rear"])
    A[2, 1] = 1
    A[3, 2] = 1
    A[4, 0] = 1
    return A, b


def _dynamic_nodes(q, nq, T=None, v=None):
    """What the dynamic offset needs, per unit steering angle: psi and v_y on the nq + 1
    nodes, the linear part of y(T), and [v, b, h]. Everything but the trigonometry is linear
    in delta, so these do not depend on the steering error."""
    T = q["t_cl"] if T is None else T
    v = q["speed"] if v is None else v
    A, b = _dynamic_system(q, v)
    F = _expm1(A * (T / nq))
    w = ca.SX.zeros(6, 1)
    w[5] = 1  # unit steering input; every linear state is delta times w
    psi, vy = [w[2]], [w[0]]
    for _ in range(nq):
        w = w + ca.mtimes(F, w)
        psi.append(w[2])
        vy.append(w[0])
    return ca.vertcat(*psi, *vy, v * w[3] + w[4], v, b, T / nq)


def _dynamic_offset_from_nodes(e, nodes, dmax, nq):
    """Rear-axle lateral offset at T from the nodes: delta (v int psi + int v_y) plus
    Simpson's rule on v (sin psi - psi) + v_y (cos psi - 1), minus b sin psi(T)."""
    n = nq + 1
    psi_w, vy_w = nodes[:n], nodes[n:2 * n]
    lin, v, b, h = nodes[2 * n], nodes[2 * n + 1], nodes[2 * n + 2], nodes[2 * n + 3]
    delta = e * dmax
    psi, vy = delta * psi_w, delta * vy_w
    corr = v * (ca.sin(psi) - psi) + vy * (ca.cos(psi) - 1)
    wts = np.ones(n)
    wts[1:-1:2], wts[2:-1:2] = 4, 2
    simpson = ca.dot(ca.DM(wts), corr) * h / 3
    return delta * lin + simpson - b * ca.sin(psi[n - 1])


def _dynamic_offset(e, q, nq, T=None, v=None):
    """Rear-axle lateral offset at T of the linear-tyre single-track model (see module doc)."""
    return _dynamic_offset_from_nodes(e, _dynamic_nodes(q, nq, T, v), _delta_max(q), nq)


def _offset(model, e, q, nq, T=None, v=None):
    if model == "kinematic":
        return _kinematic_offset(e, q, T, v)
    return _dynamic_offset(e, q, nq, T, v)


# ----------------------------------------------------------------------------- built functions


@lru_cache(maxsize=None)
def _linear_fn():
    p = ca.SX.sym("p", _NP)
    tol = _linear_expr(_unpack(p))
    return (ca.Function("tol_linear", [p], [tol, ca.jacobian(tol, p)]),
            ca.Function("tol_linear0", [p], [tol]))


@lru_cache(maxsize=None)
def _offset_fn(model, nq=DEFAULT_NQ):
    """(e, p) -> lateral offset at T_cl; for scans and tests."""
    e, p = ca.SX.sym("e"), ca.SX.sym("p", _NP)
    return ca.Function(f"offset_{model}", [e, p], [_offset(model, e, _unpack(p), nq)])


def _solver(residual, name, pre=None):
    """Wrap residual(x, r) into (x0, p) -> (x, residual, d residual / dx, d x / dp) and a
    derivative-free twin, with r = pre(p) (or p); the jacobian is the rootfinder's
    implicit-function one, chained through pre."""
    nr = residual.size_in(1)
    x, r = ca.SX.sym("x"), ca.SX.sym("r", nr)
    g = residual(x, r)
    G = ca.Function(f"g_{name}", [x, r], [g])
    dG = ca.Function(f"dg_{name}", [x, r], [ca.jacobian(g, x)])
    rf = ca.rootfinder(f"rf_{name}", "newton", G, _NEWTON)
    X0, P = ca.MX.sym("x0"), ca.MX.sym("p", pre.size_in(0) if pre is not None else nr)
    R = pre(P) if pre is not None else P
    X = rf(X0, R)
    outs = [X, G(X, R), dG(X, R)]
    return (ca.Function(f"solve_{name}", [X0, P], outs + [ca.jacobian(X, P)]),
            ca.Function(f"solve0_{name}", [X0, P], outs))


@lru_cache(maxsize=None)
def _tol_solver(model, nq=DEFAULT_NQ):
    e, p = ca.SX.sym("e"), ca.SX.sym("p", _NP)
    q = _unpack(p)
    if model == "kinematic":
        res = ca.Function("res", [e, p], [_kinematic_offset(e, q) / _budget(q) - 1])
        return _solver(res, f"tol_{model}")
    # dynamic: the integration does not depend on e, so Newton iterates on the nodes only
    nodes = _dynamic_nodes(q, nq)
    pre = ca.Function("pre", [p], [ca.vertcat(nodes, _delta_max(q), _budget(q))])
    r = ca.SX.sym("r", nodes.numel() + 2)
    y = _dynamic_offset_from_nodes(e, r[:-2], r[-2], nq)
    res = ca.Function("res", [e, r], [y / r[-1] - 1])
    return _solver(res, f"tol_{model}_{nq}", pre)


@lru_cache(maxsize=None)
def _inverse_solver(model, unknown, nq=DEFAULT_NQ):
    """Root in u = log(t_cl) or log(speed) of offset(e = tol_value) = B; parameter vector
    [tol_value, p]."""
    u, pe = ca.SX.sym("u"), ca.SX.sym("pe", _NP + 1)
    q = _unpack(pe[1:])
    kw = {"T": ca.exp(u)} if unknown == "t_cl" else {"v": ca.exp(u)}
    res = ca.Function("res", [u, pe], [_offset(model, pe[0], q, nq, **kw) / _budget(q) - 1])
    return _solver(res, f"{unknown}_{model}_{nq}")[1]


@lru_cache(maxsize=None)
def _inverse_scan_fn(model, unknown, nq=DEFAULT_NQ):
    u, pe = ca.SX.sym("u"), ca.SX.sym("pe", _NP + 1)
    q = _unpack(pe[1:])
    kw = {"T": ca.exp(u)} if unknown == "t_cl" else {"v": ca.exp(u)}
    return ca.Function("scan", [u, pe], [_offset(model, pe[0], q, nq, **kw) / _budget(q)])


@lru_cache(maxsize=64)
def _mapped(fn_key, n):
    model, nq, grad = fn_key
    if model == "linear":
        return _linear_fn()[0 if grad else 1].map(n)
    return _tol_solver(model, nq)[0 if grad else 1].map(n)


# ----------------------------------------------------------------------------- checks


def _resolve(inputs, vehicle, model=None):
    veh = get_vehicle(DEFAULT_VEHICLE if vehicle is None else vehicle)
    if model == "dynamic":
        veh.dynamics()  # the dynamic model needs the vehicle's single-track dynamics
    if inputs is None:
        inputs = veh.inputs()
    if not isinstance(inputs, ToleranceInputs):
        raise ToleranceError(f"inputs must be a ToleranceInputs, got {type(inputs).__name__}")
    return inputs, veh


def _check_model(model):
    if model not in MODELS:
        raise ToleranceError(f"unknown tolerance model {model!r}; choose one of {', '.join(MODELS)}")


def _pvec(inputs: ToleranceInputs, veh: Vehicle) -> np.ndarray:
    d = inputs.as_dict()
    for k in DYNAMIC_PARAMETERS:  # unknown dynamics: nan (only the dynamic model reads them)
        d[k] = getattr(veh, k) if veh.has_dynamics else math.nan
    d["wheelbase_ref"] = veh.wheelbase
    return np.array([float(d[k]) for k in _P])


def _stiffness_ok(p, model, nq, T=None, v=None):
    """The dynamic integrator's scaling and squaring covers |A| h up to ~2^15."""
    if model != "dynamic":
        return
    q = dict(zip(_P, p))
    v = q["speed"] if v is None else v
    T = q["t_cl"] if T is None else T
    m, Iz, Cf, Cr = q["mass"], q["yaw_inertia"], q["cornering_front"], q["cornering_rear"]
    L = q["wheelbase"]
    a = q["cg_to_front"] * L / q["wheelbase_ref"]
    b = L - a
    norm = ((Cf + Cr) / (m * v) + abs(a * Cf - b * Cr) / (Iz * v) + 2 + Cf / m
            + (a * a * Cf + b * b * Cr) / (Iz * v) + abs(a * Cf - b * Cr) / (m * v) + v + a * Cf / Iz)
    if norm * T / nq > 2 ** 15:
        raise ToleranceError(f"dynamic model: speed {v:g} m/s with T_cl {T:g} s is too stiff for "
                             f"its integrator (|A| h = {norm * T / nq:.3g}); raise the speed")


def _kinematic_cap(p):
    """(e_cap, y_cap, why): the largest admissible steering error on the rising branch of
    y(e) and its offset; why says what caps it."""
    q = dict(zip(_P, p))
    L, v, T, dmax = q["wheelbase"], q["speed"], q["t_cl"], math.radians(q["delta_max_deg"])
    e_peak = math.atan(THETA_PEAK * L / (v * T)) / dmax
    if e_peak < 1:
        return e_peak, v * T * (1 - math.cos(THETA_PEAK)) / THETA_PEAK, "turn"
    kappa = math.tan(dmax) / L
    return 1.0, 2 * math.sin(v * kappa * T / 2) ** 2 / kappa, "limit"


def _no_solution(model, p, y_max, why, e_at=None):
    q = dict(zip(_P, p))
    B = (q["lane_width"] - q["vehicle_width"]) / 2
    name = "kinematic bicycle" if model == "kinematic" else "dynamic bicycle"
    if why == "turn":
        return ToleranceError(
            f"{name}: no steering error reaches the {B:.4g} m budget in T_cl = {q['t_cl']:g} s at "
            f"{q['speed']:g} m/s: the offset peaks at {y_max:.4g} m (e = {e_at:.4g}) and the car "
            f"turns around before reaching it")
    return ToleranceError(
        f"{name}: even the full steering limit (e = 1, {q['delta_max_deg']:g} deg) moves the car only "
        f"{y_max:.4g} m in T_cl = {q['t_cl']:g} s at {q['speed']:g} m/s, short of the {B:.4g} m "
        f"budget: the tolerance would exceed the steering limit")


def _accept(e, res, slope, e_hi):
    """A root on the rising branch of y(e), within the admissible range."""
    return (math.isfinite(e) and math.isfinite(res) and abs(res) < _RES_TOL and slope > 0
            and 0 < e <= e_hi * (1 + 1e-12))


def _check_nq(nq):
    if isinstance(nq, bool) or not isinstance(nq, (int, np.integer)) or nq < 2 or nq % 2:
        raise ToleranceError(f"nq (integration steps) must be an even integer >= 2, got {nq!r}")
    return int(nq)


# ----------------------------------------------------------------------------- solving


def _solve(model, p, grad, nq=DEFAULT_NQ):
    """(tol, jacobian row or None) for one parameter vector; ToleranceError if none."""
    if model == "linear":
        f = _linear_fn()
        if grad:
            tol, J = f[0](p)
            return float(tol), np.asarray(J).ravel()
        return float(f[1](p)), None
    _stiffness_ok(p, model, nq)
    q = dict(zip(_P, p))
    e_lin = float(_linear_expr(q))
    if model == "kinematic":
        e_hi, y_cap, why = _kinematic_cap(p)
        B = (q["lane_width"] - q["vehicle_width"]) / 2
        if B > y_cap * (1 + 1e-12):
            raise _no_solution(model, p, y_cap, why, e_hi)
    else:
        e_hi = 1.0
    fg, f0 = _tol_solver(model, nq)
    f = fg if grad else f0

    def attempt(x0):
        out = f(x0, p)
        e, res, slope = float(out[0]), float(out[1]), float(out[2])
        ok = _accept(e, res, slope, e_hi)
        return ok, e, (np.asarray(out[3]).ravel() if grad else None)

    ok, e, J = attempt(min(e_lin, e_hi * (1 - 1e-9)))
    if not ok:  # Newton left the rising branch: bracket the first crossing and retry
        x0 = _first_crossing(model, p, e_hi, nq)
        ok, e, J = attempt(x0)
        if not ok:
            raise ToleranceError(f"{model} model: the rootfinder did not converge on y(T_cl) = B "
                                 f"(started at e = {x0:.4g})")
    return e, J


def _first_crossing(model, p, e_hi, nq):
    """A start inside the first bracket of y(e) = B on a geometric grid of e in (0, e_hi];
    ToleranceError if y never reaches B there."""
    q = dict(zip(_P, p))
    B = (q["lane_width"] - q["vehicle_width"]) / 2
    es = e_hi * np.geomspace(1e-7, 1, 241)
    ys = np.asarray(_offset_fn(model, nq).map(len(es))(es[None, :], np.tile(p[:, None], (1, len(es))))).ravel()
    hit = np.nonzero(ys >= B)[0]
    if hit.size == 0:
        k = int(np.nanargmax(ys))
        why = "limit" if k == len(es) - 1 else "turn"
        raise _no_solution(model, p, float(ys[k]), why, float(es[k]))
    k = int(hit[0])
    if k == 0:
        return float(es[0])
    # linear interpolation inside the bracket
    return float(es[k - 1] + (B - ys[k - 1]) * (es[k] - es[k - 1]) / (ys[k] - ys[k - 1]))


def tolerance(inputs: ToleranceInputs | None = None, model: str = "linear",
              vehicle: Vehicle | str | None = None, grad: bool = True, *,
              nq: int = DEFAULT_NQ) -> TolResult:
    """tol under ``model`` with its AD gradient for every parameter.

    ``inputs`` default to the vehicle's geometry (``vehicle.inputs()``: 3.5 m lane, 20 mph,
    T_cl 1.85 s); ``vehicle`` defaults to tesla_model_3, for which that is ToleranceInputs().
    ``grad`` holds d tol / d parameter for every ToleranceInputs field and, for ``dynamic``,
    also mass, yaw_inertia, cg_to_front, cornering_front, cornering_rear (the vehicle's, with
    a scaled to the inputs' wheelbase). ``nq``: integration steps of the dynamic model.
    """
    _check_model(model)
    inputs, veh = _resolve(inputs, vehicle, model)
    p = _pvec(inputs, veh)
    tol, J = _solve(model, p, grad, _check_nq(nq))
    g = {}
    if grad:
        names = PARAMETERS + (DYNAMIC_PARAMETERS if model == "dynamic" else ())
        g = {k: float(J[_IDX[k]]) for k in names}
    return TolResult(model, tol, g, inputs, veh.name)


# ----------------------------------------------------------------------------- grids


def _validate_grid(cols: dict, n: int, model: str):
    check_inputs({k: cols[k] for k in PARAMETERS})  # the one rule of ToleranceInputs, per point
    if model != "dynamic":  # the other models read no dynamics
        return
    for k in DYNAMIC_PARAMETERS:
        v = cols[k]
        bad = ~(np.isfinite(v) & (v > 0))
        if bad.any():
            i = int(np.argmax(bad))
            raise ToleranceError(f"{k} must be a positive finite number, got {float(v[i])!r} (grid point {i})")
    bad = cols["cg_to_front"] >= cols["wheelbase_ref"]
    if bad.any():
        i = int(np.argmax(bad))
        raise ToleranceError(f"cg_to_front {cols['cg_to_front'][i]} m must be below the vehicle's "
                             f"wheelbase {cols['wheelbase_ref'][i]} m (grid point {i})")


def tolerance_grid(inputs: ToleranceInputs | None = None, model: str = "linear",
                   vehicle: Vehicle | str | None = None, grad: bool = False, *,
                   nq: int = DEFAULT_NQ, **arrays) -> GridResult:
    """tol over arrays of parameters, broadcast together (numpy rules), e.g.
    ``tolerance_grid(model="dynamic", t_cl=T[:, None], speed=v[None, :])``.

    Keywords: any ToleranceInputs field and, for ``dynamic``, mass, yaw_inertia,
    cg_to_front, cornering_front, cornering_rear; the rest come from ``inputs`` and
    ``vehicle`` as in ``tolerance``. All points are solved in one mapped CasADi call. A point
    with no tolerance (the car turns around first, or e would exceed 1) is NaN; a bad
    parameter anywhere is a ToleranceError.
    """
    _check_model(model)
    inputs, veh = _resolve(inputs, vehicle, model)
    allowed = PARAMETERS + (DYNAMIC_PARAMETERS if model == "dynamic" else ())
    for k in arrays:
        if k not in allowed:
            raise ToleranceError(f"cannot sweep {k!r} under the {model} model; sweepable: {', '.join(allowed)}")
    base = _pvec(inputs, veh)
    try:
        swept = {k: np.asarray(v, dtype=float) for k, v in arrays.items()}
        shape = np.broadcast_shapes(*(v.shape for v in swept.values())) if swept else ()
    except (TypeError, ValueError) as exc:
        raise ToleranceError(f"grid arrays must be numeric and broadcast together: {exc}") from None
    n = int(np.prod(shape)) if shape else 1
    cols = {k: np.full(n, base[i]) for i, k in enumerate(_P)}
    for k, v in swept.items():
        cols[k] = np.broadcast_to(v, shape).ravel().astype(float)
    _validate_grid(cols, n, model)
    P = np.vstack([cols[k] for k in _P])
    names = PARAMETERS + (DYNAMIC_PARAMETERS if model == "dynamic" else ())
    tol = np.full(n, np.nan)
    J = np.full((n, _NP), np.nan) if grad else None
    nq = _check_nq(nq)
    if model == "linear":
        out = _mapped((model, nq, grad), n)(P)
        if grad:
            tol[:] = np.asarray(out[0]).ravel()
            J[:] = np.asarray(out[1]).reshape(n, _NP)
        else:
            tol[:] = np.asarray(out).ravel()
    else:
        for i in range(n):
            _stiffness_ok(P[:, i], model, nq)
        e_lin = 2 * cols["wheelbase"] * (cols["lane_width"] - cols["vehicle_width"]) / 2 / (
            cols["speed"] ** 2 * cols["t_cl"] ** 2 * np.radians(cols["delta_max_deg"]))
        if model == "kinematic":
            L, v, T = cols["wheelbase"], cols["speed"], cols["t_cl"]
            dmax = np.radians(cols["delta_max_deg"])
            e_hi = np.minimum(1.0, np.arctan(THETA_PEAK * L / (v * T)) / dmax)
        else:
            e_hi = np.ones(n)
        x0 = np.minimum(e_lin, e_hi * (1 - 1e-9))
        out = _mapped((model, nq, grad), n)(x0[None, :], P)
        e = np.asarray(out[0]).ravel()
        res = np.asarray(out[1]).ravel()
        slope = np.asarray(out[2]).ravel()
        ok = (np.isfinite(e) & (np.abs(res) < _RES_TOL) & (slope > 0) & (e > 0)
              & (e <= e_hi * (1 + 1e-12)))
        tol[ok] = e[ok]
        if grad:
            Jm = np.asarray(out[3]).reshape(n, _NP)
            J[ok] = Jm[ok]
        for i in np.nonzero(~ok)[0]:  # the slow path: existence check, bracketing, retry
            try:
                t, Ji = _solve(model, P[:, i], grad, nq)
            except ToleranceError:
                continue
            tol[i] = t
            if grad:
                J[i] = Ji
    g = {k: J[:, _IDX[k]].reshape(shape) for k in names} if grad else {}
    return GridResult(model, tol.reshape(shape), g, veh.name, tuple(arrays))


# ----------------------------------------------------------------------------- inverses


def _check_tol_value(tol_value):
    if isinstance(tol_value, bool) or not isinstance(tol_value, (int, float, np.floating)) \
            or not math.isfinite(tol_value) or tol_value <= 0:
        raise ToleranceError(f"tol_value must be a positive finite number, got {tol_value!r}")
    return float(tol_value)


def _invert(unknown, tol_value, inputs, model, vehicle, nq, lo, hi, closed_form):
    _check_model(model)
    tol_value = _check_tol_value(tol_value)
    inputs, veh = _resolve(inputs, vehicle, model)
    p = _pvec(inputs, veh)
    x_lin = closed_form(inputs, tol_value)
    if model == "linear":
        x = x_lin
    else:
        if tol_value > 1:
            raise ToleranceError(f"tol_value {tol_value:g} exceeds the steering limit (1) under "
                                 f"the {model} model")
        pe = np.concatenate([[tol_value], p])
        f = _inverse_solver(model, unknown, nq)
        u0 = math.log(min(max(x_lin, lo), hi))
        out = f(u0, pe)
        u, res, slope = float(out[0]), float(out[1]), float(out[2])
        if not (math.isfinite(u) and abs(res) < _RES_TOL and slope > 0 and lo <= math.exp(u) <= hi):
            u = _first_crossing_u(model, unknown, pe, lo, hi, nq)
            if u is None:
                raise _no_inverse(unknown, tol_value, model, lo, hi)
            out = f(u, pe)
            u, res, slope = float(out[0]), float(out[1]), float(out[2])
            if not (math.isfinite(u) and abs(res) < _RES_TOL and slope > 0):
                raise _no_inverse(unknown, tol_value, model, lo, hi)
        x = math.exp(u)
    if not (lo < x <= hi) or not math.isfinite(x):
        raise _no_inverse(unknown, tol_value, model, lo, hi)
    # the offset crosses B at x; check that the model's tolerance there is tol_value
    try:
        back = tolerance(replace(inputs, **{unknown: x}), model, veh, grad=False, nq=nq).tol
    except ToleranceError:
        back = math.nan
    if not abs(back - tol_value) <= 1e-7 * tol_value:
        raise _no_inverse(unknown, tol_value, model, lo, hi)
    return x


def _first_crossing_u(model, unknown, pe, lo, hi, nq):
    us = np.linspace(math.log(lo), math.log(hi), 400)
    n = len(us)
    _stiffness_ok(pe[1:], model, nq, **({"T": hi} if unknown == "t_cl" else {"v": lo}))
    r = np.asarray(_inverse_scan_fn(model, unknown, nq).map(n)(us[None, :], np.tile(pe[:, None], (1, n)))).ravel()
    hit = np.nonzero(r >= 1)[0]
    if hit.size == 0 or hit[0] == 0:
        return None
    k = int(hit[0])
    return float(us[k - 1] + (1 - r[k - 1]) * (us[k] - us[k - 1]) / (r[k] - r[k - 1]))


def _no_inverse(unknown, tol_value, model, lo, hi):
    if unknown == "t_cl":
        return ToleranceError(f"{model} model: no horizon T_cl in (0, {hi:g}] s has tol = {tol_value:g}")
    return ToleranceError(f"{model} model: no speed in ({lo:g}, {hi:g}] m/s has tol = {tol_value:g}")


def horizon_for(tol_value: float, inputs: ToleranceInputs | None = None, model: str = "linear",
                vehicle: Vehicle | str | None = None, *, nq: int = DEFAULT_NQ) -> float:
    """The closed-loop horizon T_cl (s) at which the model's tol equals ``tol_value``, all
    other inputs held (tol falls as T_cl grows). Root-found on log T_cl from the linear
    value; ToleranceError if there is none in (0, 60] s."""
    def lin(inp, t):
        return math.sqrt(2 * inp.wheelbase * inp.cte_budget / (inp.speed ** 2 * t * inp.delta_max))
    nq = _check_nq(nq)
    if model == "dynamic":
        inp, veh = _resolve(inputs, vehicle, model)
        _stiffness_ok(_pvec(inp, veh), model, nq, T=MAX_HORIZON_S)
    return _invert("t_cl", tol_value, inputs, model, vehicle, nq, MIN_HORIZON_S, MAX_HORIZON_S, lin)


def speed_for(tol_value: float, inputs: ToleranceInputs | None = None, model: str = "linear",
              vehicle: Vehicle | str | None = None, *, nq: int = DEFAULT_NQ) -> float:
    """The highest speed (m/s) at which the model's tol is at least ``tol_value``, all other
    inputs held: tol falls with speed, so this is where tol(speed) = tol_value. Root-found on
    log speed from the linear value; ToleranceError if there is none in the speeds a
    ToleranceInputs may hold (tolerance.RANGES: 0.01 to 100 m/s)."""
    def lin(inp, t):
        return math.sqrt(2 * inp.wheelbase * inp.cte_budget / (inp.t_cl ** 2 * t * inp.delta_max))
    lo, hi, _ = RANGES["speed"]
    return _invert("speed", tol_value, inputs, model, vehicle, _check_nq(nq), lo, hi, lin)


def parameter_vector(inputs: ToleranceInputs | None = None, vehicle: Vehicle | str | None = None) -> dict:
    """The parameters a model sees, by name (the dynamic model's a is scaled to the inputs'
    wheelbase: a' = cg_to_front * wheelbase / wheelbase_ref)."""
    inputs, veh = _resolve(inputs, vehicle)
    return dict(zip(_P, _pvec(inputs, veh).tolist()))


__all__ = ["DEFAULT_NQ", "DYNAMIC_PARAMETERS", "GridResult", "MODELS", "PARAMETERS", "THETA_PEAK",
           "TolResult", "horizon_for", "linear_tolerance", "parameter_vector", "speed_for",
           "tolerance", "tolerance_grid"]
