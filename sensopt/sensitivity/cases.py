"""The cases a sensitivity question is asked of, and their verdict at any tol.

A certificate is a pair of numbers per case, the certified bounds [lo, hi] on the
road-averaged steering bias (and, where witnesses were replayed, the exhibited values
[exh_lo, exh_hi]); only the tolerance ``tol`` depends on the vehicle and the road.
:class:`CaseBounds` is one case's view of them, in steering units:

* of a result: :func:`case_bounds` reads them off the typed records of
  :mod:`sensopt.results.records` (a :class:`~sensopt.results.records.StudyResult`'s
  :class:`~sensopt.results.records.CaseRecord` and its
  :class:`~sensopt.results.records.ClassOutcome` of one profile class; the truth from the
  case's ``closed_loop.passed``), already checked by the one reader;
* of a CSV ``case,lo,hi[,truth][,exh_lo,exh_hi]`` (published numbers from other tools:
  certified bounds only, so a violation cannot be shown).

:func:`read_cases` / :func:`read_source` read either file; :func:`verdict_at` is the
verdict rule of :mod:`sensopt.core.verdict` at any tol.

Two thresholds per case carry everything. The case is certified iff tol >= m, with
m = max(|lo|, |hi|), and violated iff tol < e, with e = max(exh_hi, -exh_lo) (only when
e > 0: a witness that stays at zero shows nothing). Since the exhibited values lie inside
the certified bounds, e <= m: certified, inconclusive and violated follow one another as
tol falls. When a case without exhibited values has the closed-loop truth ``failed``, the
verdict agrees with it when the case is *not certified* (the bound does not wrongly claim
safety), since no verdict could do better.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from ..core.errors import SensoptError
from ..core.names import safe_text
from ..core.params import TEXT_CAP, read_input_text
from ..core.storage import IntegrityError, parse_json
from ..core.verdict import CERTIFIED, INCONCLUSIVE, VIOLATED, decide
from ..results.records import CaseRecord, ResultError, StudyResult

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
    certified bounds are known (then a violation cannot be shown). Of a result, it is the
    view :meth:`of` a :class:`~sensopt.results.records.CaseRecord`; of a CSV row, the row.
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

    @classmethod
    def of(cls, case: CaseRecord, profile_class: str = "triangle", where: str = "") -> "CaseBounds":
        """The view of ``case`` (a result's record, read and self-checked by
        :mod:`sensopt.results.records`) through its class ``profile_class``: the
        :class:`~sensopt.results.records.ClassOutcome`'s certified and exhibited bounds, and
        the truth of the case's closed loop. ``where`` prefixes a message."""
        where = where or safe_text(case.name)
        if profile_class not in case.classes:
            raise SensitivityError(f"{where}: no profile class {profile_class!r} "
                                   f"(has: {', '.join(case.classes) or 'none'})")
        k = case.classes[profile_class]
        truth = _truth(case, where)
        try:
            return cls(f"{safe_text(case.model)}/{safe_text(case.condition)}", *k.certified, *k.exhibited, truth)
        except SensitivityError as e:
            raise SensitivityError(f"{where}: {e}") from None


def _truth(case: CaseRecord, where: str) -> bool | None:
    """Whether the case kept its lane in the closed loop (``closed_loop.passed``), None unknown."""
    loop = case.other.get("closed_loop")
    if loop is None:
        return None
    if not isinstance(loop, Mapping):
        raise SensitivityError(f"{where}: closed_loop must be a record or null")
    passed = loop.get("passed")
    if passed is not None and not isinstance(passed, bool):
        raise SensitivityError(f"{where}: closed_loop.passed must be true or false, got {passed!r}")
    return passed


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
        b = CaseBounds.of(c, profile_class, where)
        if b.name in seen:
            raise SensitivityError(f"{where}: case {b.name} appears twice")
        seen.add(b.name)
        out.append(b)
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


def agrees(case: CaseBounds, verdict: str, expected: str) -> bool:
    if expected == "not certified":
        return verdict not in (CERTIFIED, UNDEFINED)
    return verdict == expected
