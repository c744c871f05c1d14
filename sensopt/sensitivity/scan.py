"""The tolerance as a function of one input, and where it crosses a threshold.

The tolerance is a black box ``inputs -> tol`` (:func:`tol_function`: any model of
:func:`sensopt.vehicle.tolerance`, or a callable given for tests). :class:`Scan` evaluates
it over a domain of one positive input (T_cl, speed) on a log-spaced scan of
SCAN_POINTS points, which brackets every threshold crossing, and refines each crossing by
Brent's method (``scipy.optimize.brentq``) on log tol against log x, which for the linear
model (tol ~ T^-2, a straight line) converges in a step or two. Physical models are
decreasing in T_cl and in speed and have one crossing per threshold; for a model that is
not, every crossing the scan brackets is found (two within one scan cell would be missed)
and records say ``tol_decreasing: false``. A model that raises ToleranceError at some
input (tol undefined there) is skipped at that point; nothing is ever certified or agreed
where tol is undefined.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Callable

import numpy as np

from ..vehicle.inputs import RANGES, ToleranceError, ToleranceInputs, check_range
from ..vehicle.models import MODELS, tolerance
from .cases import SensitivityError

# s: the shortest and longest horizon looked at (the T_cl a ToleranceInputs may hold); a
# window reaching T_MIN is reported as open (lo = 0)
T_MIN, T_MAX = RANGES["t_cl"][:2]
SCAN_POINTS = 241  # log-spaced scan points that bracket the crossings (about 50 a decade over T_cl)
#: Brent's tolerances on log x: xtol absolute, rtol relative (scipy's default, 4 eps)
XTOL, RTOL, MAXITER = 1e-13, 4 * np.finfo(float).eps, 200


def model_name(model) -> str:
    return model if isinstance(model, str) else getattr(model, "__name__", type(model).__name__)


def vehicle_name(vehicle):
    if vehicle is None or isinstance(vehicle, str):
        return vehicle
    return getattr(vehicle, "name", str(vehicle))


def tol_function(model="linear", vehicle=None) -> Callable[[ToleranceInputs], float]:
    """inputs -> tol. ``model``: a name for ``sensopt.vehicle.tolerance`` ("linear",
    "kinematic", "dynamic", ...) or a callable ``inputs -> tol`` (a float or a record with
    ``.tol``), e.g. a fake model in tests."""
    if callable(model):
        def f(inputs):
            r = model(inputs)
            return float(getattr(r, "tol", r))
        return f
    if not isinstance(model, str):
        raise SensitivityError(f"model must be a model name or a callable, got {model!r}")
    if model not in MODELS:
        raise SensitivityError(f"unknown tolerance model {model!r}; choose one of {', '.join(MODELS)}")

    def g(inputs):
        return float(tolerance(inputs, model=model, vehicle=vehicle, grad=False).tol)
    return g


def tol_of_param(param: str, inputs: ToleranceInputs | None = None, model="linear",
                 vehicle=None) -> Callable[[float], float]:
    """x -> tol with ``param`` (e.g. "t_cl", "speed") set to x and the rest at ``inputs``."""
    inputs = inputs or ToleranceInputs()
    check_param(param, inputs)
    f = tol_function(model, vehicle)
    return lambda x: f(dataclasses.replace(inputs, **{param: x}))


def tol_of_tcl(inputs: ToleranceInputs | None = None, model="linear", vehicle=None) -> Callable[[float], float]:
    """T_cl -> tol, everything else at ``inputs``: the ``tol_of`` of flip_horizons/tcl_window."""
    return tol_of_param("t_cl", inputs, model, vehicle)


def check_param(param: str, inputs) -> None:
    names = [f.name for f in dataclasses.fields(inputs)]
    if param not in names:
        raise SensitivityError(f"unknown parameter {param!r}; the tolerance inputs are {', '.join(names)}")


class Scan:
    """tol as a function of one positive parameter on [lo, hi]: cached evaluations on a
    log-spaced scan, threshold crossings refined by Brent in (log x, log tol)."""

    def __init__(self, f: Callable[[float], float], lo: float, hi: float, n: int = SCAN_POINTS):
        if not (0 < lo < hi and math.isfinite(hi)):
            raise SensitivityError(f"bad domain [{lo!r}, {hi!r}]")
        self.f, self.lo, self.hi, self.cache = f, float(lo), float(hi), {}
        x = np.exp(np.linspace(math.log(lo), math.log(hi), n))
        x[0], x[-1] = lo, hi
        self.x = x
        self.y = np.array([self(v) for v in x])
        ok = np.isfinite(self.y)
        self.decreasing = bool(np.all(np.diff(self.y[ok]) <= 0))

    def __call__(self, x: float) -> float:
        x = float(x)
        if x not in self.cache:
            try:
                y = float(self.f(x))
            except ToleranceError:
                y = math.nan
            self.cache[x] = math.nan if (math.isnan(y) or y < 0) else y
        return self.cache[x]

    def _g(self, thr: float):
        def g(u):
            y = self(math.exp(u))
            if math.isnan(y):
                raise SensitivityError(f"the tolerance is undefined at {math.exp(u):.6g} inside a bracket")
            return max(-700.0, min(700.0, math.log(y / thr) if y > 0 else -700.0))
        return g

    def _root(self, i: int, thr: float) -> float:
        """The crossing of tol = thr between scan points i and i + 1 (whose evaluations are
        cached: Brent's first two come free)."""
        # scipy.optimize takes longer to import than the rest of a window command: imported
        # when the first crossing is refined, not when sensopt.sensitivity is
        from scipy.optimize import brentq

        g = self._g(thr)
        a, b = math.log(self.x[i]), math.log(self.x[i + 1])
        u = brentq(g, a, b, xtol=XTOL, rtol=RTOL, maxiter=MAXITER, disp=False)
        return float(min(max(math.exp(u), self.x[i]), self.x[i + 1]))

    def above(self, thr: float) -> np.ndarray:
        return self.y >= thr  # nan compares False

    def crossings(self, thr: float) -> list[float]:
        """Every bracketed x where tol crosses thr (thr > 0)."""
        if not thr > 0:
            return []
        s, ok = self.above(thr), np.isfinite(self.y)
        return [self._root(i, thr) for i in range(len(self.x) - 1)
                if ok[i] and ok[i + 1] and s[i] != s[i + 1]]

    def sup_above(self, thr: float):
        """sup{x: tol(x) >= thr}: inf when it holds at the domain's end, None when nowhere."""
        idx = np.flatnonzero(self.above(thr))
        if idx.size == 0:
            return None
        j = int(idx[-1])
        if j == len(self.x) - 1:
            return math.inf
        return self._root(j, thr) if np.isfinite(self.y[j + 1]) else float(self.x[j])

    def inf_below(self, thr: float):
        """inf{x: tol(x) < thr}: 0 when it holds at the domain's start, inf when nowhere."""
        idx = np.flatnonzero(np.isfinite(self.y) & (self.y < thr))
        if idx.size == 0:
            return math.inf
        i = int(idx[0])
        if i == 0:
            return 0.0
        return self._root(i - 1, thr) if np.isfinite(self.y[i - 1]) else float(self.x[i])


def pair_of(v, what: str) -> tuple:
    try:
        a, b = v
    except (TypeError, ValueError):
        raise SensitivityError(f"{what} must be a pair (lowest, highest), got {v!r}") from None
    return a, b


def check_domain(param: str, lo, hi) -> tuple:
    """A scan domain [lo, hi] of ``param``: lo < hi, both inside the range a ToleranceInputs
    may hold (tolerance.RANGES), so no scan point is outside what the tolerance accepts."""
    for end in (lo, hi):
        try:
            check_range(param, end)
        except ToleranceError as exc:
            raise SensitivityError(f"the {param} domain [{lo!r}, {hi!r}]: {exc}") from None
    if not lo < hi:
        raise SensitivityError(f"the {param} domain [{lo!r}, {hi!r}] is empty (lowest must be below highest)")
    return float(lo), float(hi)


def is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)
