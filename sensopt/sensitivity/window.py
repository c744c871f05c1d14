"""The T_cl window: the interval of T_cl over which every verdict equals the closed-loop truth.

:func:`flip_horizons` gives one case's T_cl up to which it is certified and beyond which
it is violated; :func:`tcl_window` the maximal interval of T_cl, containing the nominal
one, on which every case's verdict is the one its truth asks for (or the largest such
interval anywhere). The verdicts are piecewise constant between the crossings tol(T) = m
and tol(T) = e of every case (:class:`.scan.Scan`), so the window is exact up to the root
finder. Every record has ``as_dict()`` (plain numbers, lists and dicts, ``inf`` for
"beyond the domain").
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

from ..core.names import safe_text
from ..vehicle.inputs import ToleranceInputs
from .cases import UNDEFINED, CaseBounds, SensitivityError, agrees, expected_verdict, verdicts_at
from .scan import T_MAX, T_MIN, Scan, check_domain, is_number, model_name, tol_of_tcl


@dataclass
class FlipHorizons:
    """Where one case's verdict flips as T_cl grows (tol falls).

    ``t_cert``: certified for every T_cl up to it (tol(t_cert) = m); inf when certified over
    the whole domain, None when certified nowhere in it.
    ``t_viol``: violated for every T_cl beyond it (tol(t_viol) = e); inf when violated nowhere
    in the domain, 0 when violated everywhere in it, None when no tol makes the case violated
    (no exhibited values, or they are zero).
    For a tolerance that is not decreasing (``tol_decreasing`` false) they are the largest
    certified and the smallest violated T_cl.
    """

    name: str
    cert_threshold: float
    viol_threshold: float | None
    t_cert: float | None
    t_viol: float | None
    tol_decreasing: bool = True
    domain: tuple = (T_MIN, T_MAX)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["domain"] = list(self.domain)
        return d


def _horizons(case: CaseBounds, scan: Scan) -> FlipHorizons:
    m, e = case.cert_threshold, case.viol_threshold
    t_cert = scan.sup_above(m)
    t_viol = None if e is None else scan.inf_below(e)
    return FlipHorizons(case.name, m, e, t_cert, t_viol, scan.decreasing, (scan.lo, scan.hi))


def flip_horizons(case: CaseBounds, tol_of: Callable[[float], float] | None = None, *,
                  inputs: ToleranceInputs | None = None, model="linear", vehicle=None,
                  t_min: float = T_MIN, t_max: float = T_MAX) -> FlipHorizons:
    """The T_cl below which ``case`` is certified and above which it is violated.
    ``tol_of``: T_cl -> tol; by default ``tol_of_tcl(inputs, model, vehicle)``."""
    check_domain("t_cl", t_min, t_max)
    tol_of = tol_of or tol_of_tcl(inputs, model, vehicle)
    return _horizons(case, Scan(tol_of, t_min, t_max))


@dataclass
class WindowEnd:
    """One end of a window: the T_cl and the cases whose agreement ends there (and why)."""

    t: float
    cases: list = field(default_factory=list)
    why: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class WindowResult:
    """The interval of T_cl over which every verdict equals its expected value.

    ``at_nominal``: every verdict agrees at the nominal T_cl, and [lo, hi] is the maximal
    interval containing it; otherwise [lo, hi] is the largest such interval anywhere in the
    domain (largest hi/lo), and ``found`` is false when none exists. lo = 0 means agreement
    down to the shortest horizon checked (T_MIN), hi = the domain's end means agreement up to
    it. ``expected`` holds, per case, the verdict the truth asks for (certified for a pass,
    violated for a fail, ``not certified`` for a fail without exhibited values, the nominal
    verdict when the truth is unknown); ``mismatches``, the cases that disagree at nominal.
    """

    nominal_tcl: float
    tol_nominal: float
    at_nominal: bool
    found: bool
    lo: float | None
    hi: float | None
    ratio: float | None
    lo_end: WindowEnd | None
    hi_end: WindowEnd | None
    expected: dict
    nominal_verdicts: dict
    mismatches: list
    horizons: list
    tol_decreasing: bool
    domain: tuple = (T_MIN, T_MAX)
    model: str = ""

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["domain"] = list(self.domain)
        return d

    def format(self) -> str:
        head = f"T_cl window (nominal {self.nominal_tcl:g} s, tol {self.tol_nominal:.6g}" + \
               (f", model {self.model}" if self.model else "") + ")"
        lines = [head]
        if not self.at_nominal:
            lines.append("  at the nominal T_cl these disagree with the truth: " + ", ".join(
                f"{n} ({self.nominal_verdicts[n]}, expected {self.expected[n]})" for n in self.mismatches))
        if not self.found:
            lines.append(f"  no T_cl in (0, {self.domain[1]:g}] s makes every verdict agree")
            return "\n".join(safe_text(line) for line in lines)  # case names come from files
        where = "containing the nominal" if self.at_nominal else "elsewhere (largest)"
        lines.append(f"  every verdict agrees on [{self.lo:.6g}, {self.hi:.6g}] s {where}; "
                     f"hi/lo = {self.ratio:.6g}")
        for label, end in (("lower", self.lo_end), ("upper", self.hi_end)):
            lines.append(f"  {label} end {end.t:.6g} s: " + "; ".join(end.why))
        return "\n".join([safe_text(line) for line in lines] + [self.format_horizons()])

    def format_horizons(self) -> str:
        """Per case: the T_cl up to which it is certified and beyond which it is violated."""
        def t(v):
            if v is None:
                return "never"
            return "always" if v == 0 else ("beyond range" if math.isinf(v) else f"{v:.4g} s")

        width = max([len(safe_text(h.name)) for h in self.horizons] + [4])
        rows = [f"  {'case'.ljust(width)}  certified up to  violated beyond  expected"]
        for h in self.horizons:
            rows.append(f"  {safe_text(h.name).ljust(width)}  {t(h.t_cert):15s}  {t(h.t_viol):15s}  "
                        f"{self.expected.get(h.name, '')}")
        return "\n".join(rows)


def _geo_mid(a: float, b: float) -> float:
    return math.sqrt(a * b)


def _verdicts_where(cases, scan: Scan, t: float) -> dict:
    tol = scan(t)
    if math.isnan(tol):
        return {c.name: UNDEFINED for c in cases}
    return verdicts_at(cases, tol)


def tcl_window(cases: Sequence[CaseBounds], tol_of: Callable[[float], float] | None = None,
               nominal_tcl: float = 1.85, *, inputs: ToleranceInputs | None = None, model="linear",
               vehicle=None, t_min: float = T_MIN, t_max: float = T_MAX) -> WindowResult:
    """The robustness window over T_cl of a study (see WindowResult).

    ``tol_of``: T_cl -> tol; by default ``tol_of_tcl(inputs, model, vehicle)``.
    The verdicts are piecewise constant between the crossings tol(T) = m and tol(T) = e of
    every case, so the window is exact up to the root finder (about 1e-13 relative).
    """
    cases = list(cases)
    if not cases:
        raise SensitivityError("tcl_window needs at least one case")
    t_min, t_max = check_domain("t_cl", t_min, t_max)
    if not is_number(nominal_tcl) or not (t_min < nominal_tcl <= t_max):
        raise SensitivityError(f"nominal T_cl {nominal_tcl!r} s lies outside ({t_min:g}, {t_max:g}] s")
    label = "" if tol_of is not None else model_name(model)
    tol_of = tol_of or tol_of_tcl(inputs, model, vehicle)
    scan = Scan(tol_of, t_min, t_max)
    tol0 = scan(nominal_tcl)
    if math.isnan(tol0):
        raise SensitivityError(f"the tolerance is undefined at the nominal T_cl {nominal_tcl:g} s")
    v0 = verdicts_at(cases, tol0)
    expected = {c.name: expected_verdict(c, v0[c.name]) for c in cases}

    def agree(verdicts: dict) -> dict:
        return {c.name: agrees(c, verdicts[c.name], expected[c.name]) for c in cases}

    mismatches = [n for n, ok in agree(v0).items() if not ok]
    horizons = [_horizons(c, scan) for c in cases]

    # breakpoints: every crossing of every threshold, the nominal and the domain's ends
    points = [t_min, t_max, nominal_tcl]
    for c in cases:
        points += scan.crossings(c.cert_threshold)
        if c.viol_threshold is not None:
            points += scan.crossings(c.viol_threshold)
    bp = []
    for t in sorted(set(points)):
        if bp and t <= bp[-1] * (1 + 1e-12):
            if t == nominal_tcl:
                bp[-1] = t
            continue
        bp.append(t)
    k0 = bp.index(nominal_tcl)
    piece_verdicts = [_verdicts_where(cases, scan, _geo_mid(a, b)) for a, b in zip(bp[:-1], bp[1:])]
    piece_ok = [all(agree(v).values()) for v in piece_verdicts]

    def end(k: int, lower: bool) -> WindowEnd:
        """The window's end at breakpoint k; the inside piece lies above it when ``lower``."""
        t = bp[k]
        if lower and k == 0:
            return WindowEnd(0.0, [], [f"no flip down to {t_min:g} s (the shortest horizon checked)"])
        if not lower and k == len(bp) - 1:
            return WindowEnd(t, [], [f"the domain's end ({t_max:g} s)"])
        vin, vout = (piece_verdicts[k], piece_verdicts[k - 1]) if lower else (piece_verdicts[k - 1], piece_verdicts[k])
        ain, aout = agree(vin), agree(vout)
        names = [c.name for c in cases if ain[c.name] and not aout[c.name]]
        side = "below" if lower else "above"
        return WindowEnd(t, names, [f"{n} stops being {vin[n]} ({vout[n]} {side} {t:.6g} s)" for n in names])

    def result(at_nominal, a, b):  # a, b: breakpoint indices of the window's ends
        lo_end, hi_end = end(a, True), end(b, False)
        lo, hi = lo_end.t, hi_end.t
        return WindowResult(float(nominal_tcl), tol0, at_nominal, True, lo, hi,
                            hi / lo if lo > 0 else math.inf, lo_end, hi_end, expected, v0, mismatches,
                            horizons, scan.decreasing, (t_min, t_max), label)

    if not mismatches:
        a = k0
        while a > 0 and piece_ok[a - 1]:
            a -= 1
        b = k0
        while b < len(piece_ok) and piece_ok[b]:
            b += 1
        return result(True, a, b)
    best, k = None, 0
    while k < len(piece_ok):
        if not piece_ok[k]:
            k += 1
            continue
        a = k
        while k < len(piece_ok) and piece_ok[k]:
            k += 1
        size = math.inf if a == 0 else math.log(bp[k] / bp[a])
        if best is None or size > best[0]:
            best = (size, a, k)
    if best is None:
        return WindowResult(float(nominal_tcl), tol0, False, False, None, None, None, None, None, expected,
                            v0, mismatches, horizons, scan.decreasing, (t_min, t_max), label)
    return result(False, best[1], best[2])
