"""Profile classes: which strength profiles s in [0, 1]^P a disturbance may follow, and the
exact maximum of a piecewise-linear bound over each class.

Classes (their spec strings, as ``--profiles`` takes them):

* ``circle``        s = 1 at every pose (what endpoint testing checks);
* ``square``        one strength for the whole road;
* ``triangle``      any strength per pose (the seed paper's criterion);
* ``rate:R``        |s_{p+1} - s_p| <= R between consecutive poses (R = 0 is square, 1 triangle);
* ``segments:K``    at most K constant runs along the route;
* ``monotone``      onset (non-decreasing) or clearing (non-increasing) along the route;
  ``onset`` and ``clearing`` name one direction.

Any class can be *windowed*: the criterion is then the worst average over any W
consecutive poses instead of the road average (see :func:`windowed`).

:func:`maximise` returns a certified upper bound on max over the class of the (window or
road) mean of g_p(s_p), with the profile attaining it, from one of the back ends in
``solvers/``: ``dp`` (exact dynamic programme), ``highs`` (MILP; the certificate is the MIP
dual bound) or ``clarabel`` (LP relaxation through cvxpy: sound, looser, a cross-check).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .. import solvers as back
from ..core.timing import timed
from ..solvers import dp
from .milp import class_problem, read_profile

SOLVERS = ("dp", "highs", "clarabel")
#: the largest K of segments:K (exact in a float; any K at or above a case's poses is
#: solved as min(K, poses), the same class)
MAX_SEGMENTS = 2**53
DEFAULT_PROFILES = "circle,square,triangle,rate:0.1,segments:3,monotone"


@dataclass(frozen=True)
class ProfileClass:
    kind: str  # circle, single, free, rate, segments, onset, clearing, monotone
    param: float | int | None = None
    window: int | None = None  # W consecutive poses; None: the whole route

    @property
    def name(self) -> str:
        base = {"single": "square", "free": "triangle"}.get(self.kind, self.kind)
        if self.kind in ("rate", "segments"):
            base = f"{self.kind}:{self.param:g}"
        return base if self.window is None else f"{base}@window{self.window}"

    @property
    def base(self) -> "ProfileClass":
        return replace(self, window=None)

    def windowed(self, W: int) -> "ProfileClass":
        if int(W) != W or W < 1:
            raise ValueError(f"a window is a whole number of poses >= 1, got {W!r}")
        return replace(self, window=int(W))

    def describe(self) -> str:
        if self.kind == "rate":
            text = f"|s[p+1] - s[p]| <= {self.param:g}"
        elif self.kind == "segments":
            text = f"at most {self.param} constant segments"
        else:
            text = {
                "circle": "s = 1 at every pose",
                "single": "one strength for the whole road",
                "free": "any strength per pose",
                "onset": "non-decreasing along the route",
                "clearing": "non-increasing along the route",
                "monotone": "monotone along the route (onset or clearing)",
            }[self.kind]
        return text if self.window is None else f"{text}; worst mean over {self.window} consecutive poses"

    def project(self, s) -> np.ndarray:
        """The nearest-by-construction member of the class (used to repair a solver's profile
        that meets the class only up to its tolerance); the window does not constrain s."""
        s = np.clip(np.asarray(s, dtype=np.float64).copy(), 0.0, 1.0)
        if self.kind == "circle":
            return np.ones_like(s)
        if self.kind == "single":
            return np.full_like(s, s[0])
        if self.kind == "rate":
            r = float(self.param)
            for p in range(1, s.size):
                s[p] = min(max(s[p], s[p - 1] - r), s[p - 1] + r)
            return s
        if self.kind == "onset":
            return np.maximum.accumulate(s)
        if self.kind == "clearing":
            return np.minimum.accumulate(s)
        if self.kind == "monotone":
            return s if (np.all(np.diff(s) >= 0) or np.all(np.diff(s) <= 0)) else np.maximum.accumulate(s)
        if self.kind == "segments":
            for p in range(1, s.size):
                if abs(s[p] - s[p - 1]) <= 1e-9:
                    s[p] = s[p - 1]
            d = np.abs(np.diff(s))
            if np.count_nonzero(d) + 1 > self.param:  # keep the K - 1 largest steps
                cuts = np.sort(np.argsort(-d, kind="stable")[: self.param - 1]) + 1
                for seg in np.split(np.arange(s.size), cuts):
                    s[seg] = np.median(s[seg])
            return s
        return s

    def contains(self, s) -> bool:
        s = np.asarray(s, dtype=np.float64)
        if not np.all(np.isfinite(s)) or np.any(s < 0) or np.any(s > 1):
            return False
        d = np.diff(s)
        if self.kind == "circle":
            return bool(np.all(s == 1.0))
        if self.kind == "single":
            return bool(np.all(d == 0))
        if self.kind == "rate":
            # a projected profile meets the limit up to one rounding of s[p-1] + r
            return bool(np.all(np.abs(d) <= self.param * (1 + 1e-12) + 1e-15))
        if self.kind == "onset":
            return bool(np.all(d >= 0))
        if self.kind == "clearing":
            return bool(np.all(d <= 0))
        if self.kind == "monotone":
            return bool(np.all(d >= 0) or np.all(d <= 0))
        if self.kind == "segments":
            return int(np.count_nonzero(d)) + 1 <= self.param
        return True

    def window_members(self, s, W: int) -> np.ndarray:
        """(P - W + 1,) bool: which windows s[st:st + W] are members, the same as
        :meth:`contains` of each, by sliding counts instead of one test per window."""
        s = np.asarray(s, dtype=np.float64)
        if s.size < W:
            return np.zeros(0, dtype=bool)
        inside = _all_over(np.isfinite(s) & (s >= 0) & (s <= 1), W)
        if self.kind == "circle":
            return inside & _all_over(s == 1.0, W)
        d = np.diff(s)
        if self.kind == "single":
            return inside & _all_over(d == 0, W - 1)
        if self.kind == "rate":
            return inside & _all_over(np.abs(d) <= self.param * (1 + 1e-12) + 1e-15, W - 1)
        if self.kind == "onset":
            return inside & _all_over(d >= 0, W - 1)
        if self.kind == "clearing":
            return inside & _all_over(d <= 0, W - 1)
        if self.kind == "monotone":
            return inside & (_all_over(d >= 0, W - 1) | _all_over(d <= 0, W - 1))
        if self.kind == "segments":
            c = np.concatenate([[0], np.cumsum(d != 0)])
            return inside & (c[W - 1:] - c[:c.size - W + 1] + 1 <= self.param)
        return inside


def _all_over(ok: np.ndarray, L: int) -> np.ndarray:
    """(len(ok) - L + 1,) bool: whether ok[i:i + L] is all true, for every i (L = 0: true)."""
    c = np.concatenate([[0], np.cumsum(~np.asarray(ok, dtype=bool))])
    return c[L:] == c[:c.size - L]


def parse_profile(spec: str) -> ProfileClass:
    text = spec.strip().lower()
    named = {"circle": "circle", "square": "single", "single": "single", "triangle": "free",
             "free": "free", "monotone": "monotone", "onset": "onset", "clearing": "clearing"}
    window = None
    if "@window" in text:
        text, w = text.split("@window", 1)
        try:
            window = int(w)
        except ValueError:
            window = 0
        if window < 1:
            raise ValueError(f"profile class {spec!r}: the window must be a whole number of poses >= 1")
    if text in named:
        cls = ProfileClass(named[text])
    elif ":" in text:
        kind, _, value = text.partition(":")
        try:
            number = float(value)
        except ValueError:
            number = float("nan")
        if not math.isfinite(number):
            raise ValueError(f"profile class {spec!r}: {value!r} is not a finite number")
        if kind == "rate":
            # strengths lie in [0, 1]: a step limit above 1 limits nothing (write triangle)
            if not 0 <= number <= 1:
                raise ValueError(f"profile class {spec!r}: a rate limit R is in [0, 1] "
                                 "(0 is square, 1 is triangle)")
            cls = ProfileClass("single") if number == 0 else (
                ProfileClass("free") if number >= 1 else ProfileClass("rate", number))
        elif kind == "segments":
            # K is checked here, before anything is allocated; K at or above a case's poses
            # is that case's triangle class, and the criterion solves it with min(K, poses)
            if number != int(number) or not 1 <= number <= MAX_SEGMENTS:
                raise ValueError(f"profile class {spec!r}: K is a whole number from 1 to {MAX_SEGMENTS}")
            cls = ProfileClass("single") if number == 1 else ProfileClass("segments", int(number))
        else:
            raise ValueError(f"unknown profile class {spec!r}; use circle, square, triangle, "
                             "rate:R, segments:K, monotone, onset or clearing")
    else:
        raise ValueError(f"unknown profile class {spec!r}; use circle, square, triangle, "
                         "rate:R, segments:K, monotone, onset or clearing")
    return cls if window is None else cls.windowed(window)


def parse_profiles(text: str) -> list:
    """The classes of a comma-separated list (None: the defaults); a list that names no
    class (``""``, ``",,,"``) is an error, never the defaults."""
    out = []
    for part in (DEFAULT_PROFILES if text is None else text).split(","):
        if part.strip():
            cls = parse_profile(part)
            if cls not in out:
                out.append(cls)
    if not out:
        raise ValueError(f"no profile class given in {text!r} (leave the option out for the defaults)")
    return out


@dataclass(frozen=True)
class Maximum:
    """A certified upper bound on the class maximum of the mean of g, and a maximiser."""

    value: float
    profile: np.ndarray  # (P,) the maximiser of the bound (outside its window: 0)
    window: tuple | None  # (start, stop) of the worst window, or None
    solver: str
    status: str  # "optimal" (the bound is the exact maximum of g) or the back end's status
    seconds: float
    info: dict = field(default_factory=dict)


def _dp_kind(cls: ProfileClass):
    return {"single": ("single", None), "free": ("free", None), "rate": ("rate", cls.param),
            "segments": ("segments", cls.param), "onset": ("onset", None),
            "clearing": ("clearing", None)}[cls.kind]


def _route_max(g, cls: ProfileClass, solver: str, options: dict, grid=None, values=None) -> tuple:
    """(value of the sum, profile, status, info) over the whole chain of g; ``grid`` and
    ``values``: the candidates and g's values there, for the exact programme (``dp.maximise``)."""
    if cls.kind == "monotone":
        a = _route_max(g, replace(cls, kind="onset"), solver, options, grid, values)
        b = _route_max(g, replace(cls, kind="clearing"), solver, options, grid, values)
        best = a if a[0] >= b[0] else b
        best[3]["direction"] = "onset" if best is a else "clearing"
        return best
    if solver == "dp":
        kind, param = _dp_kind(cls)
        try:
            r = dp.maximise(g, kind, param, limit=options.get("dp_limit", 400_000), grid=grid, values=values)
            return r.value, r.profile, "optimal", {"candidates": r.candidates}
        except dp.TooLarge as exc:
            if not options.get("fallback", True):
                raise
            info = {"dp": f"too large ({exc}); solved as a MILP"}
            v, prof, status, more = _route_max(g, cls, "highs", options)
            return v, prof, status, {**info, **more}
    prob = class_problem(g, cls)
    sol = back.solve(prob, solver, time_limit=options.get("time_limit"),
                     mip_abs_gap=options.get("mip_abs_gap"), relax=(solver == "clarabel"))
    if sol.bound is None or sol.status not in ("optimal", "time_limit", "iteration_limit"):
        why = sol.info.get("solver_status") or sol.info.get("message") or ""
        raise back.SolverError(f"{solver}: {cls.name} ended {sol.status}" + (f" ({why})" if why else "")
                               + "; no bound from this back end")
    tol = float(sol.info.get("tolerance", 1e-9))
    # the back end meets each of its constraints to within tol; pad the sum for every pose
    scale = float(np.minimum(np.abs(g.slope) + np.abs(g.icpt), np.abs(g.cap)).max())
    pad = 10 * tol * g.P * (1 + scale)
    prof = read_profile(prob, sol.x) if sol.x is not None else np.zeros(g.P)
    info = {"bound": sol.bound, "incumbent": sol.objective, "pad": pad, "relaxed": sol.relaxed,
            **{k: v for k, v in sol.info.items() if isinstance(v, (int, float, str))}}
    return sol.bound + pad, prof, sol.status, info


@timed("criterion")
def maximise(g, cls: ProfileClass, solver: str = "dp", **options) -> Maximum:
    """Upper bound on max over ``cls`` of mean_p g_p(s_p) (whole route) or of the worst mean
    over ``cls.window`` consecutive poses, with the profile that attains it.

    ``g`` is a :class:`solvers.dp.PiecewiseUpper`. MILP and LP back ends work on the mean
    scaled by P (their objective is the sum), and the value is divided back.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown criterion solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    if cls.kind == "circle":
        raise ValueError("the circle class is a forward pass, not an optimisation")
    t0 = time.perf_counter()
    P = g.P
    if cls.window is None or cls.window >= P:
        W = P
        starts = [0]
    else:
        W = cls.window
        starts = range(P - W + 1)
    best = None
    grid = values = None
    if W < P and solver == "dp" and cls.base.kind != "rate":  # every window on the route's grid
        grid = g.breakpoints()
        values = g.evaluate(grid)
    for st in starts:
        sub = g if W == P else g.subset(np.arange(st, st + W))
        v, prof, status, info = _route_max(sub, cls.base, solver, options, grid,
                                           None if values is None else values[st:st + W])
        if best is None or v > best[0]:
            best = (v, prof, status, info, st)
    v, prof, status, info, st = best
    full = np.zeros(P)
    full[st:st + W] = prof
    window = None if cls.window is None else (int(st), int(st + W))
    return Maximum(float(v) / W, full, window, solver, status, time.perf_counter() - t0, info)
