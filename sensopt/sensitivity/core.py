"""How the verdicts move with the tolerance model's inputs (T_cl, speed, lane, vehicle).

A certificate is a pair of numbers per case, the certified bounds [lo, hi] on the
road-averaged steering bias (and, where witnesses were replayed, the exhibited values
[exh_lo, exh_hi]); only the tolerance ``tol`` depends on the vehicle and the road. So
every question of the form "would the verdict change if T_cl were 2.2 s, or the car drove
at 30 m/s?" is answered from the bounds alone, without certifying again:

* ``read_cases``: the bounds of one profile class from a sensopt result JSON, or from a
  CSV ``case,lo,hi[,truth]`` (published numbers from other tools: certified bounds only);
* ``verdict_at``: the verdict rule of ``sensopt.core.verdict`` at any tol;
* ``flip_horizons``: the T_cl up to which a case is certified and beyond which it is violated;
* ``tcl_window``: the interval of T_cl over which every verdict equals the closed-loop truth;
* ``sweep`` / ``plot_sweep``: tol and every verdict on a product grid of inputs;
* ``whatif``: the verdicts under changed inputs, and each case's highest certified speed
  and longest certified T_cl there.

Two thresholds per case carry everything. The case is certified iff tol >= m, with
m = max(|lo|, |hi|), and violated iff tol < e, with e = max(exh_hi, -exh_lo) (only when
e > 0: a witness that stays at zero shows nothing). Since the exhibited values lie inside
the certified bounds, e <= m: certified, inconclusive and violated follow one another as
tol falls.

Without exhibited values (a CSV of certified bounds only) a violation cannot be shown: such
a case is certified or inconclusive, never violated. When its closed-loop truth is
``failed``, the verdict agrees with it when the case is *not certified* (the bound does not
wrongly claim safety), since no verdict could do better.

Root finding. The tolerance is a black box ``t -> tol`` (any model of
``sensopt.vehicle.tolerance``, or a callable given for tests); a threshold crossing is
bracketed on a log-spaced scan of the domain (SCAN_POINTS points) and refined by Brent's
method on log tol against log T, which for the linear model (tol ~ T^-2, a straight line)
converges in a step or two. Physical models are decreasing in T_cl and in speed and have one
crossing per threshold; for a model that is not, every crossing the scan brackets is found
(two within one scan cell would be missed) and records say ``tol_decreasing: false``.
A model that raises ToleranceError at some input (tol undefined there) is skipped at that
point; nothing is ever certified or agreed where tol is undefined.

Every function returns dataclasses with ``as_dict()`` (plain numbers, lists and dicts,
``inf`` for "beyond the domain") that ``sensopt.report.tables.write_json`` writes.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..core.names import csv_text, csv_text_read, safe_text
from ..core.params import TEXT_CAP, read_input_text, require_memory
from ..results.records import ResultError
from ..vehicle.inputs import RANGES, ToleranceError, ToleranceInputs, check_range
from ..core.verdict import CERTIFIED, INCONCLUSIVE, VIOLATED, decide
from ..core.errors import SensoptError

# s: the shortest and longest horizon looked at (the T_cl a ToleranceInputs may hold); a
# window reaching T_MIN is reported as open (lo = 0)
T_MIN, T_MAX = RANGES["t_cl"][:2]
SPEED_RANGE = (0.1, 100.0)  # m/s: where whatif looks for the highest certified speed
SCAN_POINTS = 241  # log-spaced scan points that bracket the crossings (about 50 a decade over T_cl)
INVALID = "invalid"  # the sweep's verdict at inputs the model rejects (tol undefined)
UNDEFINED = "undefined"  # a verdict where tol could not be computed
TRUTH_WORDS = {"pass": True, "passed": True, "true": True, "1": True,
               "fail": False, "failed": False, "false": False, "0": False, "": None}


class SensitivityError(SensoptError, ValueError):
    """A case table, a grid or a question that cannot be answered (one-line message)."""


# ------------------------------------------------------------------ cases


def _finite(x, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x):
        raise SensitivityError(f"{what} must be a finite number, got {x!r}")
    return float(x)


@dataclass(frozen=True)
class CaseBounds:
    """One case's bounds on the road-averaged bias of one profile class, in steering units.

    ``truth``: True when the case passed the closed loop, False when it failed, None unknown.
    ``exh_lo``/``exh_hi``: the exhibited values of replayed witnesses, None when only the
    certified bounds are known (then a violation cannot be shown).
    """

    name: str
    lo: float
    hi: float
    exh_lo: float | None = None
    exh_hi: float | None = None
    truth: bool | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise SensitivityError(f"a case needs a name, got {self.name!r}")
        n = self.name
        lo, hi = _finite(self.lo, f"{n}: lo"), _finite(self.hi, f"{n}: hi")
        if lo > hi:
            raise SensitivityError(f"{n}: lo {lo!r} exceeds hi {hi!r}")
        if (self.exh_lo is None) != (self.exh_hi is None):
            raise SensitivityError(f"{n}: give both exhibited values or neither")
        if self.exh_lo is not None:
            el, eh = _finite(self.exh_lo, f"{n}: exh_lo"), _finite(self.exh_hi, f"{n}: exh_hi")
            if el > eh:
                raise SensitivityError(f"{n}: exh_lo {el!r} exceeds exh_hi {eh!r}")
            if el < lo or eh > hi:
                raise SensitivityError(f"{n}: exhibited [{el!r}, {eh!r}] escapes certified [{lo!r}, {hi!r}]")
        if self.truth not in (True, False, None):
            raise SensitivityError(f"{n}: truth must be True, False or None, got {self.truth!r}")

    @property
    def has_exhibited(self) -> bool:
        return self.exh_lo is not None

    @property
    def cert_threshold(self) -> float:
        """m: certified iff tol >= m."""
        return max(abs(self.lo), abs(self.hi))

    @property
    def viol_threshold(self) -> float | None:
        """e: violated iff tol < e; None when no tol makes the case violated."""
        if not self.has_exhibited:
            return None
        e = max(self.exh_hi, -self.exh_lo)
        return e if e > 0 else None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _truth_word(word: str):
    key = word.strip().lower()
    if key not in TRUTH_WORDS:
        raise KeyError(word)
    return TRUTH_WORDS[key]


def read_cases(path, profile_class: str = "triangle", trust_edited: bool = False) -> list[CaseBounds]:
    """The cases of a sensopt result JSON (one profile class) or of a CSV table.

    JSON: every non-vacuous case, named ``model/condition``, with the class's certified and
    exhibited bounds and the truth from ``closed_loop.passed`` when present. The file must
    verify against its integrity digest (``sensopt.core.storage``) unless ``trust_edited``.
    CSV: header ``case,lo,hi`` with optional ``truth`` (pass/passed/fail/failed/true/false/
    1/0, empty = unknown) and optional ``exh_lo,exh_hi`` (both or neither); blank lines and
    lines starting with ``#`` are skipped. Without exhibited values a case can be certified or
    inconclusive, never violated. ``profile_class`` is ignored for a CSV.
    A file that is malformed raises SensitivityError naming the file and line (or case).
    """
    return _read(path, profile_class, trust_edited, inputs=False)[0]


def read_source(path, profile_class: str = "triangle", trust_edited: bool = False):
    """(cases, tolerance inputs) of a result JSON or a CSV table (inputs: None for a CSV).

    A result's tolerance inputs are read from ``provenance.parameters.tolerance_inputs``
    and validated; a result without them, or with invalid ones, is refused.
    """
    return _read(path, profile_class, trust_edited, inputs=True)


def _read(path, profile_class: str, trust_edited: bool, inputs: bool):
    path = Path(path)
    text = read_input_text(path, "result or case table", TEXT_CAP,
                           lambda problem: SensitivityError(f"{path}: {problem}"))
    nominal = None
    if path.suffix.lower() == ".json" or (path.suffix.lower() != ".csv" and text.lstrip().startswith("{")):
        result = _load_result(path, text, trust_edited)
        cases = case_bounds(result, profile_class, path)
        if inputs:
            try:
                nominal = result.tolerance_inputs()
            except ResultError as e:
                raise SensitivityError(f"{path}: {e}") from None
    else:
        cases = _read_csv(path, text)
    if not cases:
        raise SensitivityError(f"{path}: no cases" + (" (every case is vacuous)" if path.suffix.lower() == ".json" else ""))
    return cases, nominal


def _load_result(path: Path, text: str, trust_edited: bool):
    """The typed certificate in ``text`` (see :mod:`sensopt.results.records`)."""
    from ..results.records import StudyResult
    from ..core.storage import IntegrityError, parse_json

    try:
        return StudyResult.from_dict(parse_json(text, str(path), trust_edited=trust_edited), str(path))
    except (IntegrityError, ResultError) as e:
        raise SensitivityError(str(e)) from None


def case_bounds(result, profile_class: str = "triangle", path="result") -> list[CaseBounds]:
    """The non-vacuous cases of a :class:`~sensopt.results.records.StudyResult` as CaseBounds (one
    class's certified and exhibited bounds, the truth from ``closed_loop.passed``)."""
    out, seen = [], set()
    for i, c in enumerate(result.cases):
        if c.vacuous:
            continue
        where = f"{path}: case {i + 1} ({safe_text(c.model)}/{safe_text(c.condition)})"
        name = f"{safe_text(c.model)}/{safe_text(c.condition)}"
        if profile_class not in c.classes:
            raise SensitivityError(f"{where}: no profile class {profile_class!r} (has: {', '.join(c.classes) or 'none'})")
        k = c.classes[profile_class]
        loop = c.other.get("closed_loop")
        truth = None
        if isinstance(loop, dict) and loop.get("passed") is not None:
            if not isinstance(loop["passed"], bool):
                raise SensitivityError(f"{where}: closed_loop.passed must be true or false, got {loop['passed']!r}")
            truth = loop["passed"]
        elif loop is not None and not isinstance(loop, dict):
            raise SensitivityError(f"{where}: closed_loop must be a record or null")
        if name in seen:
            raise SensitivityError(f"{where}: case {name} appears twice")
        seen.add(name)
        try:
            out.append(CaseBounds(name, *k.certified, *k.exhibited, truth))
        except SensitivityError as e:
            raise SensitivityError(f"{where}: {e}") from None
    return out


CSV_REQUIRED = ("case", "lo", "hi")
CSV_OPTIONAL = ("truth", "exh_lo", "exh_hi")


def _read_csv(path: Path, text: str) -> list[CaseBounds]:
    rows = csv.reader(io.StringIO(text))
    header, out, seen = None, [], set()
    for row in rows:
        line = rows.line_num
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        if header is None:
            header = [c.strip().lower() for c in row]
            missing = [c for c in CSV_REQUIRED if c not in header]
            unknown = [c for c in header if c not in CSV_REQUIRED + CSV_OPTIONAL]
            if missing:
                raise SensitivityError(f"{path}:{line}: missing column(s) {', '.join(missing)} "
                                       f"(header must be case,lo,hi[,truth][,exh_lo,exh_hi])")
            if unknown:
                raise SensitivityError(f"{path}:{line}: unknown column(s) {', '.join(unknown)} "
                                       f"(allowed: {', '.join(CSV_REQUIRED + CSV_OPTIONAL)})")
            if len(set(header)) != len(header):
                raise SensitivityError(f"{path}:{line}: a column appears twice")
            if ("exh_lo" in header) != ("exh_hi" in header):
                raise SensitivityError(f"{path}:{line}: give both exh_lo and exh_hi columns or neither")
            continue
        if len(row) != len(header):
            raise SensitivityError(f"{path}:{line}: {len(row)} field(s), the header has {len(header)}")
        rec = {k: v.strip() for k, v in zip(header, row)}
        name = rec["case"]
        if not name:
            raise SensitivityError(f"{path}:{line}: empty case name")
        if name in seen:
            raise SensitivityError(f"{path}:{line}: case {name!r} appears twice")
        seen.add(name)
        nums = {}
        for k in ("lo", "hi", "exh_lo", "exh_hi"):
            if k not in rec:
                continue
            if k.startswith("exh") and rec["exh_lo"] == "" and rec["exh_hi"] == "":
                nums[k] = None
                continue
            try:
                x = float(rec[k])
            except ValueError:
                raise SensitivityError(f"{path}:{line}: {k} {rec[k]!r} is not a number") from None
            if not math.isfinite(x):
                raise SensitivityError(f"{path}:{line}: {k} must be finite, got {rec[k]!r}")
            nums[k] = x
        try:
            truth = _truth_word(rec.get("truth", ""))
        except KeyError:
            raise SensitivityError(f"{path}:{line}: unknown truth {rec['truth']!r} "
                                   f"(use pass, fail, true, false, 1, 0 or leave it empty)") from None
        try:
            out.append(CaseBounds(name, nums["lo"], nums["hi"], nums.get("exh_lo"), nums.get("exh_hi"), truth))
        except SensitivityError as e:
            raise SensitivityError(f"{path}:{line}: {e}") from None
    if header is None:
        raise SensitivityError(f"{path}: empty (expected a header case,lo,hi[,truth])")
    return out


# ------------------------------------------------------------------ verdicts


def verdict_at(case: CaseBounds, tol: float) -> str:
    """The verdict of ``sensopt.core.verdict.decide`` at ``tol``: certified, violated or
    inconclusive. Without exhibited values a case that does not certify is inconclusive
    (a violation cannot be shown from certified bounds alone)."""
    if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or math.isnan(tol) or tol < 0:
        raise SensitivityError(f"tol must be a non-negative number, got {tol!r}")
    tol = float(tol)
    if not case.has_exhibited:
        return CERTIFIED if -tol <= case.lo and case.hi <= tol else INCONCLUSIVE
    return decide(case.lo, case.hi, case.exh_lo, case.exh_hi, tol)


def verdicts_at(cases: Sequence[CaseBounds], tol: float) -> dict:
    return {c.name: verdict_at(c, tol) for c in cases}


def expected_verdict(case: CaseBounds, nominal_verdict: str) -> str:
    """What the verdict should be: certified for a pass, violated for a fail (``not certified``
    when the case has no exhibited values), and the nominal verdict when the truth is unknown."""
    if case.truth is True:
        return CERTIFIED
    if case.truth is False:
        return VIOLATED if case.has_exhibited else "not certified"
    return nominal_verdict


def _agrees(case: CaseBounds, verdict: str, expected: str) -> bool:
    if expected == "not certified":
        return verdict not in (CERTIFIED, UNDEFINED)
    return verdict == expected


# ------------------------------------------------------------------ tolerance as a function


def _model_name(model) -> str:
    return model if isinstance(model, str) else getattr(model, "__name__", type(model).__name__)


def _vehicle_name(vehicle):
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
    from ..vehicle import MODELS, tolerance  # imported here: the models may pull in CasADi

    if model not in MODELS:
        raise SensitivityError(f"unknown tolerance model {model!r}; choose one of {', '.join(MODELS)}")

    def g(inputs):
        return float(tolerance(inputs, model=model, vehicle=vehicle, grad=False).tol)
    return g


def tol_of_param(param: str, inputs: ToleranceInputs | None = None, model="linear",
                 vehicle=None) -> Callable[[float], float]:
    """x -> tol with ``param`` (e.g. "t_cl", "speed") set to x and the rest at ``inputs``."""
    inputs = inputs or ToleranceInputs()
    _check_param(param, inputs)
    f = tol_function(model, vehicle)
    return lambda x: f(dataclasses.replace(inputs, **{param: x}))


def tol_of_tcl(inputs: ToleranceInputs | None = None, model="linear", vehicle=None) -> Callable[[float], float]:
    """T_cl -> tol, everything else at ``inputs``: the ``tol_of`` of flip_horizons/tcl_window."""
    return tol_of_param("t_cl", inputs, model, vehicle)


def _check_param(param: str, inputs) -> None:
    names = [f.name for f in dataclasses.fields(inputs)]
    if param not in names:
        raise SensitivityError(f"unknown parameter {param!r}; the tolerance inputs are {', '.join(names)}")


# ------------------------------------------------------------------ root finding


def _brent(g, a: float, b: float, ga: float, gb: float, xtol: float = 1e-13,
           rtol: float = 4 * np.finfo(float).eps, maxiter: int = 200) -> float:
    """A root of g in [a, b] where g(a), g(b) differ in sign (Brent's method, as scipy's brentq)."""
    xpre, xcur, fpre, fcur = a, b, ga, gb
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    if (fpre > 0) == (fcur > 0):
        raise SensitivityError("internal: the root is not bracketed")
    xblk = fblk = spre = scur = 0.0
    for _ in range(maxiter):
        if fpre != 0 and fcur != 0 and (fpre > 0) != (fcur > 0):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * abs(stry) < min(abs(spre), 3 * abs(sbis) - delta):
                spre, scur = scur, stry
            else:
                spre = scur = sbis
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        xcur += scur if abs(scur) > delta else (delta if sbis > 0 else -delta)
        fcur = g(xcur)
    return xcur


class _Scan:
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
        """The crossing of tol = thr between scan points i and i + 1."""
        g = self._g(thr)
        a, b = math.log(self.x[i]), math.log(self.x[i + 1])
        return float(min(max(math.exp(_brent(g, a, b, g(a), g(b))), self.x[i]), self.x[i + 1]))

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


# ------------------------------------------------------------------ flip horizons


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


def _horizons(case: CaseBounds, scan: _Scan) -> FlipHorizons:
    m, e = case.cert_threshold, case.viol_threshold
    t_cert = scan.sup_above(m)
    t_viol = None if e is None else scan.inf_below(e)
    return FlipHorizons(case.name, m, e, t_cert, t_viol, scan.decreasing, (scan.lo, scan.hi))


def flip_horizons(case: CaseBounds, tol_of: Callable[[float], float] | None = None, *,
                  inputs: ToleranceInputs | None = None, model="linear", vehicle=None,
                  t_min: float = T_MIN, t_max: float = T_MAX) -> FlipHorizons:
    """The T_cl below which ``case`` is certified and above which it is violated.
    ``tol_of``: T_cl -> tol; by default ``tol_of_tcl(inputs, model, vehicle)``."""
    _check_domain("t_cl", t_min, t_max)
    tol_of = tol_of or tol_of_tcl(inputs, model, vehicle)
    return _horizons(case, _Scan(tol_of, t_min, t_max))


# ------------------------------------------------------------------ the T_cl window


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


def _pair_of(v, what: str) -> tuple:
    try:
        a, b = v
    except (TypeError, ValueError):
        raise SensitivityError(f"{what} must be a pair (lowest, highest), got {v!r}") from None
    return a, b


def _check_domain(param: str, lo, hi) -> tuple:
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


def _geo_mid(a: float, b: float) -> float:
    return math.sqrt(a * b)


def _verdicts_where(cases, scan: _Scan, t: float) -> dict:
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
    t_min, t_max = _check_domain("t_cl", t_min, t_max)
    if not _is_number(nominal_tcl) or not (t_min < nominal_tcl <= t_max):
        raise SensitivityError(f"nominal T_cl {nominal_tcl!r} s lies outside ({t_min:g}, {t_max:g}] s")
    label = "" if tol_of is not None else _model_name(model)
    tol_of = tol_of or tol_of_tcl(inputs, model, vehicle)
    scan = _Scan(tol_of, t_min, t_max)
    tol0 = scan(nominal_tcl)
    if math.isnan(tol0):
        raise SensitivityError(f"the tolerance is undefined at the nominal T_cl {nominal_tcl:g} s")
    v0 = verdicts_at(cases, tol0)
    expected = {c.name: expected_verdict(c, v0[c.name]) for c in cases}

    def agree(verdicts: dict) -> dict:
        return {c.name: _agrees(c, verdicts[c.name], expected[c.name]) for c in cases}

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


# ------------------------------------------------------------------ sweeps


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    return v


def _cell(v) -> str:
    """A CSV cell that reads back to the same number (repr of a float is exact); text is
    quoted where a spreadsheet would read it as a formula (csv_text)."""
    v = _plain(v)
    return repr(float(v)) if isinstance(v, numbers.Real) and not isinstance(v, bool) else csv_text(v)


@dataclass
class SweepResult:
    """tol and every case's verdict on the product grid of ``params`` (axis i = params[i]).

    ``tol``: an array of shape (len(values[0]), len(values[1]), ...), nan where the model
    rejects the inputs; ``verdicts``: case name -> array of verdict strings of that shape
    (``invalid`` where tol is undefined).
    """

    params: list
    values: list
    tol: np.ndarray
    verdicts: dict
    model: str = ""
    vehicle: str | None = None
    base_inputs: dict = field(default_factory=dict)
    thresholds: dict = field(default_factory=dict)  # case -> [m, e]: certified iff tol >= m, violated iff tol < e

    @property
    def shape(self) -> tuple:
        return tuple(len(v) for v in self.values)

    def as_dict(self) -> dict:
        return {"params": list(self.params), "values": [list(map(_plain, v)) for v in self.values],
                "tol": self.tol.tolist(), "verdicts": {k: v.tolist() for k, v in self.verdicts.items()},
                "model": self.model, "vehicle": self.vehicle, "base_inputs": dict(self.base_inputs),
                "thresholds": {k: list(v) for k, v in self.thresholds.items()}}

    def to_csv(self, path) -> Path:
        """One row per grid point: the parameters, tol and one verdict column per case."""
        from ..core.storage import write_text

        f = io.StringIO(newline="")
        w = csv.writer(f)
        w.writerow([csv_text(h) for h in list(self.params) + ["tol"] + list(self.verdicts)])
        for idx in np.ndindex(*self.shape):
            w.writerow([_cell(self.values[i][j]) for i, j in enumerate(idx)]
                       + [_cell(self.tol[idx])] + [csv_text(v[idx]) for v in self.verdicts.values()])
        return write_text(path, f.getvalue())

    @classmethod
    def from_csv(cls, path, n_params: int | None = None) -> "SweepResult":
        """Read back what ``to_csv`` wrote. The parameters are the columns before ``tol``."""
        path = Path(path)
        text = read_input_text(path, "sweep table", TEXT_CAP, lambda problem: SensitivityError(f"{path}: {problem}"))
        rows = list(csv.reader(io.StringIO(text, newline="")))
        if not rows or "tol" not in rows[0]:
            raise SensitivityError(f"{path}: not a sweep table (no tol column)")
        head = [csv_text_read(h) for h in rows[0]]
        k = head.index("tol") if n_params is None else n_params
        params, names = head[:k], head[k + 1:]
        try:
            pts = [tuple(float(x) for x in r[:k]) for r in rows[1:]]
            tols = [float(r[k]) for r in rows[1:]]
        except (ValueError, IndexError) as e:
            raise SensitivityError(f"{path}: bad row ({e})") from None
        values = [list(dict.fromkeys(p[i] for p in pts)) for i in range(k)]
        shape = tuple(len(v) for v in values)
        if math.prod(shape) != len(pts):
            raise SensitivityError(f"{path}: {len(pts)} rows do not make the grid {shape}")
        tol = np.array(tols).reshape(shape)
        verdicts = {n: np.array([csv_text_read(r[k + 1 + j]) for r in rows[1:]]).reshape(shape)
                    for j, n in enumerate(names)}
        return cls(params, values, tol, verdicts)


#: the most points a sweep evaluates (each is one tolerance evaluation, about 0.25 ms for
#: the linear model: a million take minutes)
MAX_SWEEP_POINTS = 1_000_000


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def require_sweep(sizes: dict, cases: int = 1) -> int:
    """The number of points of a product grid (parameter -> number of values), refused
    before anything is allocated above MAX_SWEEP_POINTS or by the memory rule (the tol
    array, a verdict per case and point, and the records written of them)."""
    n = math.prod(sizes.values()) if sizes else 0
    shape = "x".join(str(k) for k in sizes.values())
    if n > MAX_SWEEP_POINTS:
        raise SensitivityError(f"a sweep grid of {shape} = {n} points is more than the "
                               f"{MAX_SWEEP_POINTS} a sweep evaluates")
    require_memory(f"a sweep grid of {shape} points with {cases} case(s)", n * 64 * (2 + cases),
                   SensitivityError)
    return n


def sweep(cases: Sequence[CaseBounds], base_inputs: ToleranceInputs | None = None,
          grids: dict | None = None, model="linear", vehicle=None) -> SweepResult:
    """tol and each case's verdict at every point of the product of ``grids``
    (parameter name -> values), the other inputs at ``base_inputs``."""
    base = base_inputs or ToleranceInputs()
    if not grids:
        raise SensitivityError("sweep needs at least one parameter grid, e.g. {'t_cl': [1, 1.5, 2]}")
    names = [c.name for c in cases]
    sizes = {p: int(np.size(vals)) for p, vals in grids.items()}
    require_sweep(sizes, len(names))  # before a grid is copied or a point evaluated
    params, values = [], []
    for p, vals in grids.items():
        _check_param(p, base)
        vals = [_plain(v) for v in np.asarray(vals, dtype=object).ravel()]
        if not vals:
            raise SensitivityError(f"the grid of {p} is empty")
        try:
            check_range(p, vals)
        except ToleranceError as exc:
            raise SensitivityError(f"the grid of {p}: {exc}") from None
        params.append(p)
        values.append(vals)
    if len(set(names)) != len(names):
        raise SensitivityError("case names must be distinct")
    clash = set(names) & (set(params) | {"tol"})
    if clash:
        raise SensitivityError(f"case name(s) {', '.join(sorted(clash))} clash with a column of the sweep")
    f = tol_function(model, vehicle)
    shape = tuple(len(v) for v in values)
    tol = np.full(shape, np.nan)
    verdicts = {n: np.full(shape, INVALID, dtype="<U12") for n in names}
    for idx in np.ndindex(*shape):
        try:
            t = f(dataclasses.replace(base, **{p: values[i][j] for i, (p, j) in enumerate(zip(params, idx))}))
        except ToleranceError:
            continue
        if math.isnan(t) or t < 0:
            continue
        tol[idx] = t
        for c in cases:
            verdicts[c.name][idx] = verdict_at(c, t)
    return SweepResult(params, values, tol, verdicts, _model_name(model), _vehicle_name(vehicle), base.as_dict(),
                       {c.name: [c.cert_threshold, c.viol_threshold] for c in cases})


VERDICT_CODES = {CERTIFIED: 0, INCONCLUSIVE: 1, VIOLATED: 2}


def plot_sweep(result: SweepResult, path, cases: Sequence[str] | None = None) -> Path:
    """Contours of tol and of each case's verdict over the first two grid parameters.

    Each verdict panel shows the verdict at every grid point (cells, no interpolation between
    verdicts) with the exact boundaries drawn as contours of tol: tol = m (solid, the edge of
    certified) and tol = e (dashed, the edge of violated).

    Further parameters are held at their base value when it is on the grid, else at their
    first value. Needs matplotlib (``pip install matplotlib``); without it SensitivityError.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.colors import BoundaryNorm, ListedColormap, LogNorm
    except ImportError:
        raise SensitivityError("plot_sweep needs matplotlib (pip install matplotlib); "
                               "SweepResult.to_csv writes the same numbers") from None
    if len(result.params) < 2 or min(len(v) for v in result.values[:2]) < 2:
        raise SensitivityError("plot_sweep needs two grid parameters with at least two values each")
    names = list(cases) if cases is not None else list(result.verdicts)
    unknown = [n for n in names if n not in result.verdicts]
    if unknown:
        raise SensitivityError(f"no case {unknown[0]!r} in the sweep")
    sl, held = [slice(None), slice(None)], []
    for p, vals in zip(result.params[2:], result.values[2:]):
        b = result.base_inputs.get(p)
        j = vals.index(b) if b in vals else 0
        sl.append(j)
        held.append(f"{p} = {vals[j]:g}")
    sl = tuple(sl)
    x, y = np.asarray(result.values[0], float), np.asarray(result.values[1], float)
    px, py = result.params[0], result.params[1]
    n = 1 + len(names)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
    ax = axes.flat[0]
    tol = result.tol[sl].T
    pos = tol[np.isfinite(tol) & (tol > 0)]
    if pos.size and pos.max() > 10 * pos.min():  # tol ~ 1/(v T)^2 spans decades: log levels
        levels = np.geomspace(pos.min(), pos.max(), 21)
        cs = ax.contourf(x, y, tol, levels=levels, norm=LogNorm(pos.min(), pos.max()), cmap="viridis")
    else:
        cs = ax.contourf(x, y, tol, levels=20, cmap="viridis")
    ax.contour(x, y, tol, levels=cs.levels[::4], colors="k", linewidths=0.4)
    fig.colorbar(cs, ax=ax, label="tol (steering units)", format="%.3g")
    ax.set_title(f"tol ({result.model})" if result.model else "tol")
    cmap = ListedColormap(["#2e9e4f", "#e8c547", "#d1453b"])
    norm = BoundaryNorm([-0.5, 0.5, 1.5, 2.5], cmap.N)
    for ax, name in zip(list(axes.flat)[1:], names):
        codes = np.vectorize(lambda v: VERDICT_CODES.get(v, np.nan), otypes=[float])(result.verdicts[name][sl]).T
        ax.pcolormesh(x, y, np.ma.masked_invalid(codes), shading="nearest", cmap=cmap, norm=norm)
        lines = sorted({t for t in result.thresholds.get(name, []) if t is not None and t > 0})
        if lines and np.isfinite(tol).any():  # the exact boundaries: tol = m and tol = e
            ax.contour(x, y, tol, levels=lines, colors="k", linewidths=0.8, linestyles=["-", "--"][:len(lines)])
        ax.set_title(safe_text(name), fontsize=9)  # a case name from a file: never drawn raw
    for ax in list(axes.flat)[:n]:
        ax.set_xlabel(px)
        ax.set_ylabel(py)
        b = (result.base_inputs.get(px), result.base_inputs.get(py))
        if all(isinstance(v, numbers.Real) for v in b):
            ax.plot(*b, marker="+", color="w", markersize=10, mew=2)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(color=cmap(i), label=v) for v, i in VERDICT_CODES.items()],
               loc="lower center", ncol=3, frameon=False)
    if held:
        fig.suptitle(", ".join(held), fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97 if held else 1))
    from ..core.storage import write_atomic

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        write_atomic(path, lambda f: fig.savefig(f, dpi=120, format=fmt))
    except ValueError as e:  # matplotlib: a format it cannot write
        raise SensitivityError(f"{path}: cannot write a figure ({e})") from None
    finally:
        plt.close(fig)
    return path


# ------------------------------------------------------------------ what if


@dataclass
class WhatIfCase:
    """One case under the nominal and the new inputs. ``max_speed`` / ``max_tcl``: the
    highest speed (m/s) and longest T_cl (s) at which it is certified, everything else at the
    new inputs; inf when certified over the whole range looked at, None when nowhere in it."""

    name: str
    verdict_nominal: str
    verdict_new: str
    changed: bool
    truth: bool | None
    max_speed: float | None
    max_tcl: float | None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class WhatIfResult:
    model: str
    vehicle: str | None
    nominal_inputs: dict
    new_inputs: dict
    changed_inputs: dict  # parameter -> [nominal, new]
    tol_nominal: float
    tol_new: float
    cases: list
    changes: list  # names of the cases whose verdict changed
    speed_range: tuple = SPEED_RANGE
    tcl_range: tuple = (T_MIN, T_MAX)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["speed_range"], d["tcl_range"] = list(self.speed_range), list(self.tcl_range)
        return d

    def format(self) -> str:
        ch = ", ".join(f"{k} {a:g} -> {b:g}" if isinstance(a, numbers.Real) and isinstance(b, numbers.Real)
                       else f"{k} {a!r} -> {b!r}" for k, (a, b) in self.changed_inputs.items()) or "nothing"
        lines = [f"what if {ch}: tol {self.tol_nominal:.6g} -> {self.tol_new:.6g} ({self.model})"]
        w = max([len(safe_text(c.name)) for c in self.cases] + [4])  # names from a file, escaped

        def num(v, unit):
            return "never" if v is None else ("beyond range" if v == math.inf else f"{v:.4g} {unit}")
        lines.append(f"  {'case'.ljust(w)}  {'nominal':<12}  {'new':<12}  max speed    max T_cl")
        for c in self.cases:
            mark = "*" if c.changed else " "
            lines.append(f"{mark} {safe_text(c.name).ljust(w)}  {c.verdict_nominal:<12}  {c.verdict_new:<12}  "
                         f"{num(c.max_speed, 'm/s'):<11}  {num(c.max_tcl, 's')}")
        lines.append(f"  * verdict changed ({len(self.changes)} of {len(self.cases)}); max speed / T_cl: "
                     "the highest at which the case stays certified, the rest at the new inputs")
        return "\n".join(lines)


def whatif(cases: Sequence[CaseBounds], nominal_inputs: ToleranceInputs | None = None,
           new_inputs: ToleranceInputs | None = None, model="linear", vehicle=None, *,
           speed_range: tuple = SPEED_RANGE, tcl_range: tuple = (T_MIN, T_MAX)) -> WhatIfResult:
    """Each case's verdict under ``nominal_inputs`` and ``new_inputs``, every change marked,
    and its highest certified speed and longest certified T_cl at the new inputs."""
    nominal = nominal_inputs or ToleranceInputs()
    new = new_inputs or nominal
    speed_range = _check_domain("speed", *_pair_of(speed_range, "speed_range"))
    tcl_range = _check_domain("t_cl", *_pair_of(tcl_range, "tcl_range"))
    f = tol_function(model, vehicle)
    tol_n, tol_new = f(nominal), f(new)
    if not (0 <= tol_n < math.inf and 0 <= tol_new < math.inf):
        raise SensitivityError(f"the tolerance model gives {tol_n!r} and {tol_new!r}: not tolerances")
    vs = _Scan(lambda v: f(dataclasses.replace(new, speed=v)), *speed_range)
    ts = _Scan(lambda t: f(dataclasses.replace(new, t_cl=t)), *tcl_range)
    out = []
    for c in cases:
        a, b = verdict_at(c, tol_n), verdict_at(c, tol_new)
        out.append(WhatIfCase(c.name, a, b, a != b, c.truth, vs.sup_above(c.cert_threshold),
                              ts.sup_above(c.cert_threshold)))
    nd, wd = nominal.as_dict(), new.as_dict()
    changed = {k: [nd[k], wd[k]] for k in nd if nd[k] != wd.get(k)}
    return WhatIfResult(_model_name(model), _vehicle_name(vehicle), nd, wd, changed, tol_n, tol_new, out,
                        [c.name for c in out if c.changed], tuple(speed_range), tuple(tcl_range))


__all__ = [
    "CaseBounds", "FlipHorizons", "case_bounds", "SensitivityError", "SweepResult", "WhatIfCase", "WhatIfResult",
    "WindowEnd", "WindowResult", "expected_verdict", "flip_horizons", "plot_sweep", "read_cases",
    "sweep", "tcl_window", "tol_function", "tol_of_param", "tol_of_tcl", "verdict_at", "verdicts_at",
    "whatif",
]
