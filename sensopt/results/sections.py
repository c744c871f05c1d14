"""The sections the closed loop adds to a case: typed records of exactly the JSON written.

A case of a world study carries, beside its profile classes (:mod:`sensopt.results.records`):

    closed_loop          ClosedLoopRecord   the study's own laps of the rendered condition (s = 1)
    driven               DrivenRecord       its witnesses driven round the laps (certify --drive)
      driven[]           DrivenWitnessRecord  one driven profile: class, side, strengths, outcome
    cte                  CteRecord          the CTE criterion (certify --cte)
      classes{}          CteClassRecord     per profile class: certified and exhibited worst |CTE|
        driven           LapRecord          the class's witness driven round one lap
    lap_mean_calibrated  LapMeanCalibrated  the lap-mean verdict at the model-calibrated T_cl

Each is a frozen record read from one JSON object (:meth:`Section.from_dict`, which also
builds it in the pipeline): its declared fields checked and typed, every other field kept as
written in ``other``, and ``keys``, the fields present in the order written, so that
:meth:`Section.to_dict` gives back the very JSON it was read from (numbers untouched, nulls
kept). Verdicts come from :mod:`sensopt.core.verdict` (a CTE section's is
:func:`~sensopt.core.verdict.cte_verdict` of its worst |CTE|, checked on reading).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

from ..core.verdict import FAIL, PASS, UNFINISHED, WITHIN_MARGIN, cte_verdict, driven_leaves_lane
from .checks import NUM, FrozenMap, InconsistentResult, ResultError, check_value, close, frozen, is_num

#: the mark of a failure between the test cases in Table 1, and its note
BETWEEN_MARK = "\u2021"
BETWEEN_NOTE = (f"{BETWEEN_MARK} a failure between the test cases: a driven witness leaves the lane while "
                "the rendered condition (s = 1) keeps it")


#: a number that may be inf or NaN (a lap that diverged): ``real`` (``real|null``)
REAL = "real"


@dataclass(frozen=True, kw_only=True)
class Section:
    """One JSON object of a case, typed: ``FIELDS`` maps a JSON key to (attribute, kind); a
    kind is a JSON kind of :func:`~sensopt.results.checks.check_value` (``number|null`` ...),
    a Section class (``(cls,)`` when null is allowed too: ``(cls, None)``), or ``[cls]`` / ``{cls}``
    for a list or a table of them. Declared fields absent from the JSON are None."""

    other: Mapping = field(default_factory=FrozenMap)  # the fields this record does not declare, as written
    keys: tuple = ()  # the fields present, in the order written

    FIELDS: ClassVar[dict] = {}

    @classmethod
    def from_dict(cls, d, where: str):
        """The record of JSON object ``d``, checked; a one-line ResultError naming ``where``."""
        if isinstance(d, cls):
            return d
        if not isinstance(d, Mapping):
            raise ResultError(f"{where}: not a record")
        values, other = {}, {}
        for key, v in d.items():
            spec = cls.FIELDS.get(key)
            if spec is None:
                other[key] = v
            else:
                values[spec[0]] = _read(where, key, spec[1], v)
        rec = cls(**values, other=frozen(other), keys=tuple(d))
        rec.check(where)
        return rec

    def check(self, where: str) -> None:
        """What the fields must agree on beyond their types (none by default)."""

    def has(self, key: str) -> bool:
        """Whether the JSON has the field ``key`` (a declared field may be null)."""
        return key in self.keys

    def to_dict(self) -> dict:
        attrs = {key: spec[0] for key, spec in self.FIELDS.items()}
        return {k: _json(getattr(self, attrs[k]) if k in attrs else self.other[k]) for k in self.keys}


def _read(where: str, key: str, kind, v):
    """A declared field's value, checked as ``kind`` (numbers are kept as written)."""
    if isinstance(kind, list):  # a list of records
        check_value(where, key, "array", v)
        return tuple(kind[0].from_dict(x, f"{where}: {key}[{i}]") for i, x in enumerate(v))
    if isinstance(kind, set):  # a table of records
        (sub,) = kind
        check_value(where, key, "object", v)
        return FrozenMap((name, sub.from_dict(x, f"{where}: {key} {name!r}")) for name, x in v.items())
    if isinstance(kind, tuple):  # a record, or null
        if v is None and len(kind) > 1:
            return None
        return kind[0].from_dict(v, f"{where}: {key}")
    if kind.startswith(REAL):
        if v is None and kind.endswith("|null"):
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ResultError(f"{where}: {key} must be a number, got {v!r}")
        return v
    check_value(where, key, kind, v)
    return tuple(v) if isinstance(v, list) else v


def _json(v):
    if isinstance(v, Section):
        return v.to_dict()
    if isinstance(v, tuple):
        return [_json(x) for x in v]
    if isinstance(v, FrozenMap):
        return {k: _json(x) for k, x in v.items()}
    return v


def outcome_word(passed, verdict) -> str:
    """A lap record's verdict (pass, fail, unfinished, within the reproducibility margin); a
    record from before verdicts were recorded: its pass/fail."""
    if verdict in (PASS, FAIL, UNFINISHED, WITHIN_MARGIN):
        return verdict
    return PASS if passed else FAIL


@dataclass(frozen=True, kw_only=True)
class LapRecord(Section):
    """One driven lap (or a profile's laps): whether it kept the lane, its verdict, worst |CTE|."""

    passed: bool | None = None
    verdict: str | None = None
    margin_m: float | None = None
    worst_cte_m: float | None = None
    worst_cte_after_1s_m: float | None = None
    fail_step: int | None = None
    steps: int | None = None

    FIELDS: ClassVar[dict] = {
        "passed": ("passed", "boolean"), "verdict": ("verdict", "string"), "margin_m": ("margin_m", REAL),
        "worst_cte_m": ("worst_cte_m", REAL), "worst_cte_after_1s_m": ("worst_cte_after_1s_m", "real|null"),
        "fail_step": ("fail_step", "integer|null"), "steps": ("steps", "integer")}

    @property
    def outcome(self) -> str:
        return outcome_word(self.passed, self.verdict)

    @property
    def leaves_lane(self) -> bool:
        """It did not pass and is not within the reproducibility margin (core.verdict's rule)."""
        return driven_leaves_lane({"passed": self.passed, "verdict": self.verdict})


@dataclass(frozen=True, kw_only=True)
class ClosedLoopRecord(LapRecord):
    """The study's closed-loop record of a case (its laps of the rendered condition, s = 1),
    as the world study recorded it, without its traces."""

    student: str | None = None
    condition: str | None = None
    laps: tuple | None = None

    FIELDS: ClassVar[dict] = {**LapRecord.FIELDS, "student": ("student", "string"),
                              "condition": ("condition", "string"), "laps": ("laps", "array")}

    @property
    def passed_beyond_margin(self) -> bool:
        """It kept the lane beyond the reproducibility margin (a lap within it is no pass)."""
        return bool(self.passed) and (self.verdict or PASS) == PASS


@dataclass(frozen=True, kw_only=True)
class DrivenWitnessRecord(Section):
    """One driven profile of a case: its class, side, strengths and the drive's outcome."""

    profile_class: str | None = None
    side: str | None = None
    s_range: tuple | None = None
    s_star: float | None = None
    passed: bool | None = None
    verdict: str | None = None
    worst_cte_m: float | None = None
    worst_cte_after_1s_m: float | None = None

    FIELDS: ClassVar[dict] = {
        "class": ("profile_class", "string"), "side": ("side", "string"), "s_range": ("s_range", "pair"),
        "s_star": ("s_star", "number|null"), "passed": ("passed", "boolean"), "verdict": ("verdict", "string"),
        "worst_cte_m": ("worst_cte_m", REAL), "worst_cte_after_1s_m": ("worst_cte_after_1s_m", "real|null")}

    @property
    def outcome(self) -> str:
        return outcome_word(self.passed, self.verdict)


@dataclass(frozen=True, kw_only=True)
class DrivenRecord(Section):
    """The witnesses of a case driven round the study's laps (:mod:`sensopt.closedloop.confirm`)."""

    summary: str | None = None
    condition_passed: bool | None = None
    between_test_cases: bool | None = None
    driven: tuple = ()

    FIELDS: ClassVar[dict] = {
        "summary": ("summary", "string"), "condition_passed": ("condition_passed", "boolean"),
        "between_test_cases": ("between_test_cases", "boolean"), "driven": ("driven", [DrivenWitnessRecord])}

    def cell(self) -> str:
        """Table 1's cell: the summary, marked when a failure lies between the test cases."""
        return (self.summary or "") + (f" {BETWEEN_MARK}" if self.between_test_cases else "")


@dataclass(frozen=True, kw_only=True)
class CteClassRecord(Section):
    """One profile class of a CTE section: certified and exhibited worst |CTE| (m), where."""

    certified_worst_cte_m: float | None = None
    exhibited_worst_cte_m: float | None = None
    gap_m: float | None = None
    direction: str | None = None
    side: str | None = None
    driven: LapRecord | None = None

    FIELDS: ClassVar[dict] = {
        "certified_worst_cte_m": ("certified_worst_cte_m", NUM),
        "exhibited_worst_cte_m": ("exhibited_worst_cte_m", NUM), "gap_m": ("gap_m", NUM),
        "direction": ("direction", "string"), "side": ("side", "string"), "driven": ("driven", (LapRecord, None))}


@dataclass(frozen=True, kw_only=True)
class CteRecord(Section):
    """The CTE criterion of a case (:mod:`sensopt.closedloop.cte`): worst |CTE| through the
    closed-loop error model against the lane budget, per profile class, and its verdict."""

    student: str | None = None
    condition: str | None = None
    vacuous: bool | None = None
    verdict: str | None = None
    budget_m: float | None = None
    certified_worst_cte_m: float | None = None
    exhibited_worst_cte_m: float | None = None
    driven_worst_cte_m: float | None = None
    driven_leaves_lane: bool | None = None
    margin_m: float | None = None
    classes: Mapping | None = None  # class name -> CteClassRecord
    nonlinear: Mapping | None = None
    model_error: Mapping | None = None
    laps: tuple | None = None
    calibrated_t_cl: Mapping | None = None

    FIELDS: ClassVar[dict] = {
        "student": ("student", "string"), "condition": ("condition", "string"), "vacuous": ("vacuous", "boolean"),
        "verdict": ("verdict", "string"), "budget_m": ("budget_m", NUM),
        "certified_worst_cte_m": ("certified_worst_cte_m", NUM), "exhibited_worst_cte_m": ("exhibited_worst_cte_m", NUM),
        "driven_worst_cte_m": ("driven_worst_cte_m", "real|null"),
        "driven_leaves_lane": ("driven_leaves_lane", "boolean"), "margin_m": ("margin_m", NUM),
        "classes": ("classes", {CteClassRecord}), "nonlinear": ("nonlinear", "object|null"),
        "model_error": ("model_error", "object"), "laps": ("laps", "array"),
        "calibrated_t_cl": ("calibrated_t_cl", "object")}

    @property
    def decided(self) -> bool:
        """A section with a verdict (a vacuous case's has none)."""
        return not self.vacuous and self.verdict is not None

    def validation_errors(self) -> tuple:
        """(tick by tick, on a lap's worst |CTE|): the error model's largest error against the
        driven bias laps its laps record (m; NaN without them). The second is the rule of
        :func:`sensopt.closedloop.errormodel.lap_worst_error`, read off the record."""
        val = [lap["validation"] for lap in self.laps or () if isinstance(lap, Mapping) and lap.get("validation")]
        tick = max((v["worst_error_m"] for v in val), default=float("nan"))
        lap = max((abs(r["model_worst_cte_m"] - r["world_worst_cte_m"]) for v in val for r in v["laps"]),
                  default=float("nan"))
        return tick, lap

    def check(self, where: str) -> None:
        """Its verdict (:func:`~sensopt.core.verdict.cte_verdict`) and worst values agree with
        its classes and driven laps; a vacuous section (no verdict) has nothing to agree."""
        if not self.decided:
            return
        if not self.classes:
            raise ResultError(f"{where}: no classes: its verdict cannot be checked")
        budget = check_value(where, "budget_m", NUM, self.budget_m)
        worst = check_value(where, "certified_worst_cte_m", NUM, self.certified_worst_cte_m)
        cert, leaves = [], False
        for name, r in self.classes.items():
            at = f"{where}: class {name!r}"
            c = check_value(at, "certified_worst_cte_m", NUM, r.certified_worst_cte_m)
            e = check_value(at, "exhibited_worst_cte_m", NUM, r.exhibited_worst_cte_m)
            if e > c + 1e-12:
                raise InconsistentResult(f"{at}: exhibited worst |CTE| {e!r} m exceeds the certified {c!r} m")
            cert.append(c)
            if r.driven is not None and r.driven.leaves_lane:
                leaves = True
        if not close(worst, max(cert)):
            raise InconsistentResult(f"{where}: certified_worst_cte_m {worst!r} is not its classes' worst ({max(cert)!r})")
        if self.has("driven_leaves_lane") and self.driven_leaves_lane is not leaves:
            raise InconsistentResult(f"{where}: driven_leaves_lane {self.driven_leaves_lane!r}, but its driven "
                                     f"witnesses {'leave' if leaves else 'keep'} the lane")
        if self.has("margin_m") and not (is_num(self.margin_m) and abs(self.margin_m - (budget - worst)) <= 1e-9):
            raise InconsistentResult(f"{where}: margin_m {self.margin_m!r} is not budget_m minus the certified "
                                     f"worst |CTE| ({budget - worst!r})")
        want = cte_verdict(worst, budget, leaves)
        if self.verdict != want:
            raise InconsistentResult(f"{where}: verdict {self.verdict!r}, but its certified worst |CTE| {worst!r} m "
                                     f"against the budget {budget!r} m gives {want!r}")


@dataclass(frozen=True, kw_only=True)
class LapMeanCalibrated(Section):
    """The lap-mean (triangle) verdict at the T_cl the error model calibrates (its tol is the
    constant bias that leaves the lane first); checked against the case's triangle class."""

    t_cl_s: float | None = None
    tol: float | None = None
    verdict: str | None = None

    FIELDS: ClassVar[dict] = {"t_cl_s": ("t_cl_s", "number|null"), "tol": ("tol", "number|null"),
                              "verdict": ("verdict", "string")}


#: a case's sections: JSON key -> the record of its value (None allowed: a vacuous case's)
SECTIONS = {"closed_loop": ClosedLoopRecord, "driven": DrivenRecord, "cte": CteRecord,
            "lap_mean_calibrated": LapMeanCalibrated}

__all__ = ["BETWEEN_MARK", "BETWEEN_NOTE", "ClosedLoopRecord", "CteClassRecord", "CteRecord", "DrivenRecord",
           "DrivenWitnessRecord", "LapMeanCalibrated", "LapRecord", "SECTIONS", "Section", "outcome_word"]
