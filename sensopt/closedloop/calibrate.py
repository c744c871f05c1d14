"""T_cl calibration: the smallest constant steering bias that puts a policy out of its lane.

For a policy (the pure-pursuit expert, or a student that steers from rendered crops) the
standard laps (:func:`~sensopt.sim.laps.start_states` at the given offsets) are
driven with a constant bias added to every command, separately for each sign. Bisection on
the bias magnitude finds ``b_crit``: the least bias (to ``tol``) at which at least one lap
leaves the lane. The bracket's lower end starts at b = 0, which must pass (if it does not,
the calibration says so and stops); the upper end starts at ``b_start`` and doubles until a
lap fails, up to ``b_max``.

``b_crit`` is then read as a tolerance: the closed-loop horizon T_cl at which
``tol(T_cl) == b_crit`` under every tolerance model of :mod:`sensopt.vehicle` (looked up at
call time, so models added there appear here), found by bisection on log T_cl (tol
decreases with T_cl). For the linear model this is T_cl = sqrt(2 L B / (v^2 delta_max b)).

Cost. A lap is a full traversal (about 575 ticks on the highway); a student renders one
crop per running lap per tick, so a passing evaluation is the expensive kind. Three things
keep the number of crops down, none of which changes the answer when each lap's pass/fail is
monotone in the bias:

* the laps are driven with ``stop_at = budget``, so a lap ends at the tick it leaves the lane;
* when an evaluation fails, the laps that passed it are dropped from the rest of that sign's
  search (each has its own critical bias above the new upper end, so it cannot decide the
  group's verdict below it);
* both signs are driven in one batch (a per-lap bias), sharing the b = 0 laps.

Monotonicity is assumed, not checked: bisection returns a bracket [b_pass, b_crit] of width
at most ``tol`` with a passing lower end and a failing upper end, which is a pass/fail
transition of the lap group, and the least one when the verdict is monotone.
"""
from __future__ import annotations

import math
import numbers
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..sim.laps import LAP_OFFSETS, default_max_steps, drive, expert_policy, start_states, student_policy
from ..sim.roads import LANE_WIDTH, Route, get_route
from .. import vehicle as vehicle_models
from ..sim.vehicle import VehicleParams, cte_budget
from ..core.errors import SensoptError
from ..vehicle.inputs import RANGES, ToleranceInputs

SIGNS = (("+", 1.0), ("-", -1.0))
T_MIN, T_MAX = RANGES["t_cl"][:2]  # s, the range searched for an implied T_cl: what a ToleranceInputs holds
T_REL_TOL = 1e-12  # relative precision of the implied T_cl
#: the finest bisection width on the bias: above float64's spacing at any bias up to b_max's
#: limit (1e6, spacing 1.2e-10), so halving always makes progress and the search ends
MIN_PRECISION = 1e-9


class CalibrationError(SensoptError, ValueError):
    """Calibration inputs that cannot be used (one-line message)."""


# ----------------------------------------------------------------------------- policies

# ----------------------------------------------------------------------------- T_cl from tol

def tolerance_inputs(params: VehicleParams = VehicleParams(), lane_width: float = LANE_WIDTH,
                     t_cl: float = 1.0):
    """The :class:`~sensopt.vehicle.inputs.ToleranceInputs` of the world's vehicle in its lane."""
    return ToleranceInputs.of(params.vehicle, lane_width, params.speed, t_cl)


def linear_t_cl(b: float, params: VehicleParams = VehicleParams(), lane_width: float = LANE_WIDTH) -> float:
    """The linear model's T_cl in closed form: sqrt(2 L B / (v^2 delta_max b))."""
    budget = cte_budget(lane_width, params)
    return math.sqrt(2 * params.wheelbase * budget / (params.speed ** 2 * params.delta_max * b))


def solve_t_cl(b: float, tol_of, t0: float = 1.0, rel: float = T_REL_TOL):
    """The T_cl (s) with ``tol_of(T_cl) == b`` for a tolerance decreasing in T_cl.

    Bisection on log T_cl: the bracket is grown from ``t0`` by factors of 2 (within
    [T_MIN, T_MAX]) until tol(lo) >= b >= tol(hi), then halved until hi / lo - 1 <= rel.
    Returns ``(t_cl, note)``: ``t_cl`` None with a one-line ``note`` when no T_cl in range
    gives ``b`` (the model's tol never gets that large or that small) or tol is seen
    increasing.
    """
    if not (isinstance(b, numbers.Real) and math.isfinite(b) and b > 0):
        raise CalibrationError(f"the bias to match must be a positive finite number, got {b!r}")
    lo = hi = float(t0)
    f_lo = f_hi = float(tol_of(lo))
    if f_lo >= b:  # tol(t0) too large: grow the upper end
        while f_hi > b:
            lo, f_lo = hi, f_hi
            if hi >= T_MAX:
                return None, f"tol stays above {b:.6g} up to T_cl = {T_MAX:g} s (tol {f_hi:.6g})"
            hi = min(2 * hi, T_MAX)
            f_hi = float(tol_of(hi))
            if f_hi > f_lo:
                return None, f"tol increases with T_cl between {lo:.6g} and {hi:.6g} s"
    else:  # tol(t0) too small: shrink the lower end
        while f_lo < b:
            hi, f_hi = lo, f_lo
            if lo <= T_MIN:
                return None, f"tol stays below {b:.6g} down to T_cl = {T_MIN:g} s (tol {f_lo:.6g})"
            lo = max(lo / 2, T_MIN)
            f_lo = float(tol_of(lo))
            if f_lo < f_hi:
                return None, f"tol increases with T_cl between {lo:.6g} and {hi:.6g} s"
    if f_lo == b:
        return lo, ""
    if f_hi == b:
        return hi, ""
    u_lo, u_hi = math.log(lo), math.log(hi)
    while u_hi - u_lo > rel:
        u = 0.5 * (u_lo + u_hi)
        if u in (u_lo, u_hi):
            break
        f = float(tol_of(math.exp(u)))
        if f >= b:
            u_lo = u
        else:
            u_hi = u
    return math.exp(0.5 * (u_lo + u_hi)), ""


def _models(models):
    known = tuple(vehicle_models.MODELS)  # at call time: models added later appear here
    if models is None:
        return known
    models = (models,) if isinstance(models, str) else tuple(models)
    unknown = [m for m in models if m not in known]
    if unknown or not models:
        raise CalibrationError(f"unknown tolerance model(s) {', '.join(map(repr, unknown)) or '(none)'}; "
                               f"choose from {', '.join(known)}")
    return models


def implied_t_cl(b: float, params: VehicleParams = VehicleParams(), lane_width: float = LANE_WIDTH,
                 models=None) -> dict:
    """Per tolerance model: ``{"t_cl_s": T or None, "tol_check": tol(T), "note": str}``."""
    out = {}
    for model in _models(models):
        def tol_of(t, model=model):
            inputs = tolerance_inputs(params, lane_width, t)
            return vehicle_models.tolerance(inputs, model, grad=False).tol

        try:
            t, note = solve_t_cl(b, tol_of)
        except ValueError as exc:  # a model that cannot evaluate somewhere in the range
            t, note = None, f"{type(exc).__name__}: {exc}"
        out[model] = {"t_cl_s": t, "tol_check": None if t is None else float(tol_of(t)), "note": note}
    return out


# ----------------------------------------------------------------------------- calibration

@dataclass
class SignResult:
    """One sign's search. ``b_crit`` (magnitude, network units) fails, ``b_pass`` passes,
    ``b_crit - b_pass <= tol``; ``failing_laps`` (indices into the offsets) fail at b_crit."""

    sign: str
    status: str  # "found", "fails_at_zero" or "no_failure" (no lap fails up to b_max)
    b_crit: float | None = None
    b_pass: float | None = None
    failing_laps: list = field(default_factory=list)
    evaluations: int = 0
    laps: int = 0  # laps driven by this sign's search (the shared b = 0 laps not included)
    ticks: int = 0  # simulated steps over those laps
    history: list = field(default_factory=list)  # (b, verdict, laps passed / driven) per evaluation
    t_cl: dict = field(default_factory=dict)  # model -> {"t_cl_s", "tol_check", "note"}


@dataclass
class Calibration:
    route: str
    offsets: list
    params: dict
    lane_width: float
    budget: float
    tol: float
    b_start: float
    b_max: float
    models: list
    passes_at_zero: bool
    zero_laps: list  # per lap at b = 0: passed, worst |CTE|, fail_step, steps
    signs: dict  # "+" / "-" -> SignResult
    seconds: float = 0.0
    note: str = ""

    @property
    def laps(self) -> int:
        """Every lap driven, the b = 0 laps included."""
        return len(self.zero_laps) + sum(s.laps for s in self.signs.values())

    def as_dict(self) -> dict:
        d = asdict(self)
        d["laps"] = self.laps
        return d


def _number(name, v, hi=None, lo=None):
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
        raise CalibrationError(f"{name} must be a positive finite number, got {v!r}")
    if hi is not None and v > hi:
        raise CalibrationError(f"{name} must be at most {hi}, got {v!r}")
    if lo is not None and v < lo:
        raise CalibrationError(f"{name} must be at least {lo:g}, got {v!r}")
    return float(v)


def check_precision(v, name: str = "tol") -> float:
    """The bisection width on the bias: positive, finite, at least :data:`MIN_PRECISION`."""
    return _number(name, v, lo=MIN_PRECISION)


def calibrate(route, policy, params: VehicleParams = VehicleParams(), lane_width: float = LANE_WIDTH,
              tol: float = 1e-4, models=None, offsets=LAP_OFFSETS, b_start: float = 1.0 / 16,
              b_max: float = 1.0, max_steps=None, log=None, loop=None) -> Calibration:
    """Find b_crit for both signs of bias, and the T_cl each tolerance model implies.

    ``route``: a Route or a route name, or a sequence of them (a study's tour: its loop in
    each direction; the laps are then every offset on every route, route by route);
    ``policy``: a ``drive`` policy, or one per route. The lane budget is
    ``cte_budget(lane_width, params)``. ``models`` None means every model in
    ``sensopt.vehicle.MODELS`` at call time. ``log(str)`` hears of every evaluation.
    """
    t_start = time.perf_counter()
    log = log or (lambda msg: None)
    routes = [get_route(r) if isinstance(r, str) else r
              for r in (route if isinstance(route, (list, tuple)) else [route])]
    for r in routes:
        if not isinstance(r, Route):
            raise CalibrationError(f"route must be a Route or a route name, got {type(r).__name__}")
    if not routes:
        raise CalibrationError("no route to calibrate on")
    policies = list(policy) if isinstance(policy, (list, tuple)) else [policy] * len(routes)
    if len(policies) != len(routes):
        raise CalibrationError(f"{len(policies)} policies for {len(routes)} routes")
    tol = check_precision(tol)
    b_max = _number("b_max", b_max, hi=1e6)
    b_start = min(_number("b_start", b_start), b_max)
    models = _models(models)
    budget = cte_budget(lane_width, params)
    off = [tuple(map(float, o)) for o in np.asarray(offsets, dtype=np.float64).reshape(-1, 2)]
    states = [start_states(r, off) for r in routes]  # also validates the offsets
    n = len(off) * len(routes)  # lap i: offset i % len(off) on route i // len(off)
    caps = [default_max_steps(r, params) if max_steps is None else max_steps for r in routes]

    def run(jobs):
        """Drive (lap index, signed bias) jobs in one batch per route; the LapResults."""
        out = [None] * len(jobs)
        for k, r in enumerate(routes):
            mine = [j for j, (i, _) in enumerate(jobs) if i // len(off) == k]
            if not mine:
                continue
            rows = np.array([jobs[j][0] % len(off) for j in mine])
            bias = np.array([jobs[j][1] for j in mine], dtype=np.float64)
            for j, res in zip(mine, drive(r, policies[k], states[k][rows], params, bias=bias,
                                          budget=budget, stop_at=budget, max_steps=caps[k], loop=loop)):
                out[j] = res
        return out

    t0 = time.perf_counter()
    zero = run([(i, 0.0) for i in range(n)])
    zero_laps = [{"passed": r.passed, "worst_cte_m": r.worst_cte, "fail_step": r.fail_step,
                  "steps": r.steps} for r in zero]
    passes = all(r.passed for r in zero)
    log(f"b = 0: {sum(r.passed for r in zero)}/{n} laps pass ({time.perf_counter() - t0:.1f} s)")
    common = dict(route=",".join(r.name for r in routes), offsets=[list(o) for o in off], params=params.as_dict(),
                  lane_width=float(lane_width), budget=budget, tol=tol, b_start=b_start,
                  b_max=b_max, models=list(models), passes_at_zero=passes, zero_laps=zero_laps)
    if not passes:
        bad = [i for i, r in enumerate(zero) if not r.passed]
        note = (f"the policy fails at b = 0 (lap(s) {', '.join(map(str, bad))} of {n} leave the lane "
                f"or do not finish): there is no bracket to search, b_crit is undefined")
        signs = {s: SignResult(s, "fails_at_zero", failing_laps=bad) for s, _ in SIGNS}
        return Calibration(**common, signs=signs, seconds=time.perf_counter() - t_start, note=note)

    # per sign: [lo, hi] with lo passing and hi failing (hi None while growing), the laps in play
    search = {s: {"sgn": g, "lo": 0.0, "hi": None, "next": b_start, "active": list(range(n)),
                  "failing": [], "done": False, "res": SignResult(s, "found")} for s, g in SIGNS}
    while True:
        jobs, owners = [], []
        for s, st in search.items():
            if st["done"]:
                continue
            b = st["next"] if st["hi"] is None else 0.5 * (st["lo"] + st["hi"])
            st["b"] = b
            for i in st["active"]:
                jobs.append((i, st["sgn"] * b))
                owners.append(s)
        if not jobs:
            break
        t0 = time.perf_counter()
        results = run(jobs)
        dt = time.perf_counter() - t0
        for s, st in search.items():
            if st["done"]:
                continue
            mine = [(i, r) for (i, _), o, r in zip(jobs, owners, results) if o == s]
            res, b = st["res"], st["b"]
            res.evaluations += 1
            res.laps += len(mine)
            res.ticks += sum(r.steps for _, r in mine)
            failed = [i for i, r in mine if not r.passed]
            res.history.append([b, "fail" if failed else "pass", len(mine) - len(failed), len(mine)])
            log(f"{s}{b:.6f}: {len(mine) - len(failed)}/{len(mine)} laps pass "
                f"({dt:.1f} s for the batch of {len(jobs)})")
            if failed:
                st["hi"], st["failing"] = b, failed
                st["active"] = failed  # the laps that passed at b cannot fail below it
            else:
                st["lo"] = b
                if st["hi"] is None:
                    if b >= b_max:
                        res.status = "no_failure"
                        res.b_pass = b
                        st["done"] = True
                        continue
                    st["next"] = min(2 * b, b_max)
            if st["hi"] is not None and (st["hi"] - st["lo"] <= tol
                                         or not st["lo"] < 0.5 * (st["lo"] + st["hi"]) < st["hi"]):
                st["done"] = True  # narrow enough, or no float left between the ends

    signs = {}
    for s, st in search.items():
        res = st["res"]
        if res.status == "found":
            res.b_crit, res.b_pass, res.failing_laps = st["hi"], st["lo"], st["failing"]
            res.t_cl = implied_t_cl(res.b_crit, params, lane_width, models)
        signs[s] = res
    missing = [s for s, r in signs.items() if r.status == "no_failure"]
    note = (f"no lap fails for sign {', '.join(missing)} up to b = {b_max:g}" if missing else "")
    return Calibration(**common, signs=signs, seconds=time.perf_counter() - t_start, note=note)


def calibrate_study(built, which=None, log=None, condition: str = "clear", tol: float = 1e-4,
                    models=None, **kwargs) -> dict:
    """Calibrate the expert and students of a built world study; a JSON-ready record.

    ``which``: names among "expert" and the study's students (default: all of them).
    The laps are the study's (``LAP_OFFSETS[:spec.laps]``), students drive from crops
    rendered in ``condition``, through the study's own loop (``[world.loop]``: latency,
    actuator, vehicle model). Extra keywords go to :func:`calibrate`.
    """
    log = log or (lambda msg: None)
    spec = built.config.spec
    if not hasattr(spec, "route"):
        raise CalibrationError(f"study {built.config.name} is not a world study")
    students = {name: (path, arch) for name, path, arch in built.students}
    which = ("expert", *students) if which is None else tuple(which)
    unknown = [w for w in which if w != "expert" and w not in students]
    if unknown:
        raise CalibrationError(f"study {built.config.name} has no policy {', '.join(unknown)}; "
                               f"choose from expert, {', '.join(students)}")
    tour = spec.tour
    params = spec.params
    offsets = LAP_OFFSETS[: spec.laps]
    files = built.manifest.get("files", {})
    record = {
        "study": built.config.name, "folder": str(built.folder),
        "digest": built.manifest.get("digest"), "route": spec.route, "route_length_m": tour.routes[0].length,
        "directions": list(tour.directions),
        "offsets": [list(o) for o in offsets], "params": params.as_dict(), "loop": spec.loop.as_dict(),
        "lane_width_m": LANE_WIDTH,
        "budget_m": cte_budget(LANE_WIDTH, params), "tol": tol, "condition": condition,
        "crop": {"rows": list(spec.crop_rows), "size": list(spec.size), "supersample": spec.supersample},
        "policies": {},
    }
    for name in which:
        if name == "expert":
            policy = [expert_policy(r, params, loop=spec.loop) for r in tour.routes]
            about = {"kind": "expert", "policy": "pure pursuit (sensopt.sim.expert)"}
        else:
            path, arch = students[name]
            net = built.network(name)
            policy = [student_policy(r, net, spec.crop, condition) for r in tour.routes]
            about = {"kind": "student", "arch": arch, "file": path.name,
                     "sha256": files.get(path.name), "network": "float64 sensopt.network.model.Network"}
        log(f"calibrating {name}")
        cal = calibrate(list(tour.routes), policy, params, LANE_WIDTH, tol, models, offsets,
                        log=lambda m, name=name: log(f"  {name} {m}"), loop=spec.loop, **kwargs)
        record["policies"][name] = {**about, **cal.as_dict()}
        log(f"{name}: " + summary_line(cal))
    return record


def summary_line(cal: Calibration) -> str:
    if not cal.passes_at_zero:
        return cal.note
    parts = []
    for s, r in cal.signs.items():
        if r.status != "found":
            parts.append(f"{s}: {r.status}")
            continue
        t = ", ".join(f"{m} {v['t_cl_s']:.4f} s" if v["t_cl_s"] is not None else f"{m} n/a"
                      for m, v in r.t_cl.items())
        parts.append(f"{s}: b_crit {r.b_crit:.5f} ({r.laps} laps; T_cl {t})")
    return f"{'; '.join(parts)} [{cal.seconds:.1f} s]"
