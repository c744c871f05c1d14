"""Confirming a certificate by driving it: the witnesses of every case, driven round the
study's laps.

A certificate speaks of a lap-averaged steering bias; the lane is kept or lost in a lap.
For every certify case (``model/condition`` of a result, as ``certify`` and ``demo`` write
it) except the vacuous clear-against-clear ones, :func:`confirm_case` drives, with
:func:`.drive.drive_profile` (pixel blend, the study's loop and laps):

* the ``square`` witness: the one strength s* along the whole route;
* the witness of every other whole-route class except ``circle`` (``triangle``: any
  strength per pose; the constrained classes ``rate:R``, ``segments:K``, ``monotone``), on
  the worse side (larger |exhibited|), interpolated along station between captured poses
  (windowed classes are left out: their witnesses are the same profiles judged on a window);

and takes the rendered condition itself (s = 1 everywhere, the ``circle``) from the study's
closed-loop record (driven here when the record lacks the case). A witness of a certified
case is the profile that comes closest to the band's edge; driving it tests the certificate
where the lap-mean criterion says least. For a certified case only the ``square`` and
``triangle`` witnesses are driven (``CERTIFIED_DRIVEN``): the constrained classes' witnesses
lie inside the triangle's band too, and a full passing lap costs minutes of rendering.

Words (:attr:`Confirmation.summary`): for a case that is not certified, ``confirmed by
driving square at s* = 0.60`` when a driven witness leaves the lane (the first failing one
in class order) and ``drives clean`` when every one keeps it; for a certified case,
``drives clean`` or ``but square at s* = 0.60 leaves the lane``. A case is a **failure
between the test cases** when a driven witness fails while the rendered condition (s = 1)
passes: a failure that testing the rendered conditions would not have found.

Every drive is kept under the ``parts`` folder (named by a digest of the study, the
student's weights, the condition, the profile and the loop) by :mod:`sensopt.core.cache`'s
rule, so an interrupted run drives only what it had not finished. :func:`confirm_cases`
changes no case: a case's ``driven`` section is :meth:`Confirmation.record`, attached by
:func:`sensopt.closedloop.cases.drive_witnesses`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..core import cache
from ..core.provenance import file_sha256
from ..core.verdict import CERTIFIED, FAIL, PASS, WITHIN_MARGIN
from ..results.records import CaseRecord
from ..results.sections import ClosedLoopRecord, DrivenRecord
from .drive import DriveError, Profile, drive_profile, witness_profile

NOT_DRIVEN = ("circle",)  # s = 1 everywhere: the rendered condition, the closed-loop record's lap
CERTIFIED_DRIVEN = ("square", "triangle")  # what is driven of a certified case


@dataclass(frozen=True)
class DrivenWitness:
    """One driven profile of a case: the class, side and strengths, and the drive's outcome."""

    profile_class: str
    side: str
    s_min: float
    s_max: float
    s_star: float | None  # the square's one strength
    passed: bool
    worst_cte_m: float
    worst_cte_after_1s_m: float | None
    verdict: str = ""  # the drive's (.closedloop.case_verdict); "" read as pass / fail

    @property
    def outcome(self) -> str:
        return self.verdict or (PASS if self.passed else FAIL)

    def label(self) -> str:
        return (f"{self.profile_class} at s* = {self.s_star:.2f}" if self.s_star is not None
                else f"{self.profile_class} witness")

    def as_dict(self) -> dict:
        return {"class": self.profile_class, "side": self.side, "s_range": [self.s_min, self.s_max],
                "s_star": self.s_star, "passed": self.passed, "verdict": self.outcome,
                "worst_cte_m": self.worst_cte_m,
                "worst_cte_after_1s_m": self.worst_cte_after_1s_m}


@dataclass(frozen=True)
class Confirmation:
    """What driving says of one case that the certificate did not certify."""

    model: str
    condition: str
    verdict: str
    condition_passed: bool  # the rendered condition (s = 1) in closed loop
    driven: tuple = field(default_factory=tuple)  # DrivenWitness, class order of the case

    @property
    def failures(self) -> list:
        """The driven witnesses that leave the lane beyond the reproducibility margin."""
        return [d for d in self.driven if not d.passed and d.outcome != WITHIN_MARGIN]

    @property
    def marginal(self) -> list:
        """The driven witnesses whose worst |CTE| is within the reproducibility margin of
        the budget: neither keeping nor leaving the lane on every CPU."""
        return [d for d in self.driven if d.outcome == WITHIN_MARGIN]

    @property
    def between_test_cases(self) -> bool:
        """A driven witness fails while the rendered condition passes."""
        return bool(self.failures) and self.condition_passed

    @property
    def summary(self) -> str:
        if not self.driven:
            return "nothing to drive"
        if self.failures:
            first = self.failures[0].label()
            return (f"but {first} leaves the lane" if self.verdict == CERTIFIED
                    else f"confirmed by driving {first}")
        if self.marginal:
            return f"{self.marginal[0].label()} ends within the reproducibility margin of the lane edge"
        return "drives clean"

    def as_dict(self) -> dict:
        return {"summary": self.summary, "condition_passed": self.condition_passed,
                "between_test_cases": self.between_test_cases,
                "driven": [d.as_dict() for d in self.driven]}

    def record(self) -> DrivenRecord:
        """The case's ``driven`` section (:class:`~sensopt.results.sections.DrivenRecord`)."""
        return DrivenRecord.from_dict(self.as_dict(), f"{self.model}/{self.condition}: driven")


def _drive_identity(built, student_sha: str, condition: str, profile) -> dict:
    """What a drive is computed from: the study (its build's digest), the student's weights,
    the condition, the profile's shape and the loop."""
    flat = profile.kind != "constant" and len(set(profile.values)) == 1  # drives as a constant
    shape = ({"constant": profile.value if profile.kind == "constant" else profile.values[0]}
             if profile.kind == "constant" or flat
             else {"stations": list(profile.stations), "values": list(profile.values)})
    return {"study": built.config.name, "digest": (built.manifest or {}).get("digest"),
            "student": student_sha, "condition": condition, "profile": shape,
            "loop": built.config.spec.loop.as_dict(), "laps": built.config.spec.laps}


def _student_sha(built, student: str) -> str:
    for name, path, _ in built.students:
        if name == student:
            return file_sha256(path)
    raise DriveError(f"study {built.config.name!r} has no student {student!r}")


def _condition_passed(built, student: str, condition: str, parts, log) -> bool:
    """Whether the rendered condition (s = 1) keeps the lane, beyond the reproducibility
    margin (a case within it is not called a pass)."""
    rec = (built.closed_loop or {}).get("cases", {}).get(f"{student}/{condition}")
    if rec is None:
        rec = _drive(built, student, condition, None, 1.0, parts, log)
    return ClosedLoopRecord.from_dict(rec, f"the closed loop of {student}/{condition}").passed_beyond_margin


def _drive(built, student, condition, witness, constant, parts, log, about=None, caps=None,
           student_sha=None) -> dict:
    """The drive record of one profile (a witness list, or a constant), kept in ``parts``
    (:func:`sensopt.core.cache.cached`). ``caps`` and ``student_sha``: the study's captures
    and the student's file digest, when the caller has them (read once per case, not once
    per drive)."""
    profile = (Profile(f"{constant:g}", "constant", value=float(constant)) if witness is None
               else witness_profile(built, witness, f"{student}/{condition} witness",
                                    source={"path": "this run", **(about or {})}, captures=caps))
    e = cache.entry(parts, _drive_identity(built, student_sha or _student_sha(built, student), condition, profile),
                    prefix="drive-", digits=20)

    def compute() -> dict:
        result = drive_profile(built, student, condition, profile, log=log)
        return {"passed": result.passed, "verdict": result.verdict,
                "lap_margins_m": [float(lap.margin_m) for lap in result.laps], "worst_cte_m": result.worst_cte_m,
                "worst_cte_after_1s_m": result.worst_cte_after_1s_m, "seconds": result.seconds}

    return cache.cached(e, compute, "drive part", log)


def _record(case) -> CaseRecord:
    return case if isinstance(case, CaseRecord) else CaseRecord.from_dict(case, "case")


def confirm_case(built, case, parts=None, log=None, student=None) -> Confirmation | None:
    """Drive the witnesses of one certify case (a :class:`~sensopt.results.records.CaseRecord`,
    or its JSON) of ``built``'s student ``student`` (default the case's model); None for a
    vacuous case (clear against clear: nothing to drive)."""
    case = _record(case)
    if case.vacuous:
        return None
    student, condition = student or case.model, case.condition
    passed_at_one = _condition_passed(built, student, condition, parts, log)
    caps, sha = built.captures(), _student_sha(built, student)
    driven = []
    for cls, k in case.classes.items():
        if cls in NOT_DRIVEN or "@" in cls:  # the condition itself, and windowed classes
            continue
        if case.verdict == CERTIFIED and cls not in CERTIFIED_DRIVEN:
            continue
        side = k.worse_side
        w = [float(v) for v in getattr(k, f"witness_{side}")]
        single = cls == "square"
        rec = _drive(built, student, condition, None if single else w, w[0] if single else None,
                     parts, log, {"case": f"{student}/{condition}", "class": cls, "side": side},
                     caps, sha)
        driven.append(DrivenWitness(cls, side, min(w), max(w), w[0] if single else None,
                                    bool(rec["passed"]), float(rec["worst_cte_m"]),
                                    rec["worst_cte_after_1s_m"], str(rec.get("verdict", ""))))
    return Confirmation(student, condition, case.verdict, passed_at_one, tuple(driven))


def confirm_cases(built, cases, parts=None, log=None, student=None) -> dict:
    """:func:`confirm_case` for every case (records or their JSON; none is changed):
    ``{model/condition: Confirmation}`` of the cases that are not vacuous."""
    out = {}
    for c in map(_record, cases):
        conf = confirm_case(built, c, parts, log, student)
        if conf is not None:
            out[c.name] = conf
    return out


__all__ = ["CERTIFIED_DRIVEN", "Confirmation", "DrivenWitness", "NOT_DRIVEN", "confirm_case", "confirm_cases"]
