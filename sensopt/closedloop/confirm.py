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

Every drive is kept as a sealed JSON under the ``parts`` folder (named by a digest of the
study, the student's weights, the condition, the profile and the loop), so an interrupted
run drives only what it had not finished.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..sim.laps import FAIL, PASS, WITHIN_MARGIN
from .drive import DriveError, drive_profile, witness_profile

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
        from ..core.verdict import CERTIFIED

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


def _worse_side(k: dict) -> str:
    lo, hi = (float(x) for x in k["exhibited"])
    return "hi" if abs(hi) >= abs(lo) else "lo"


def _drive_key(built, student_sha: str, condition: str, profile) -> str:
    flat = profile.kind != "constant" and len(set(profile.values)) == 1  # drives as a constant
    shape = ({"constant": profile.value if profile.kind == "constant" else profile.values[0]}
             if profile.kind == "constant" or flat
             else {"stations": list(profile.stations), "values": list(profile.values)})
    payload = {"study": built.config.name, "digest": (built.manifest or {}).get("digest"),
               "student": student_sha, "condition": condition, "profile": shape,
               "loop": built.config.spec.loop.as_dict(), "laps": built.config.spec.laps}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:20]


def _student_sha(built, student: str) -> str:
    from ..core.provenance import file_sha256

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
    return bool(rec["passed"]) and rec.get("verdict", PASS) == PASS


def _drive(built, student, condition, witness, constant, parts, log, about=None, caps=None,
           student_sha=None) -> dict:
    """The drive record of one profile (a witness list, or a constant), resumed from ``parts``.
    ``caps`` and ``student_sha``: the study's captures and the student's file digest, when the
    caller has them (read once per case, not once per drive)."""
    from ..core.storage import read_json, write_json
    from .drive import Profile

    profile = (Profile(f"{constant:g}", "constant", value=float(constant)) if witness is None
               else witness_profile(built, witness, f"{student}/{condition} witness",
                                    source={"path": "this run", **(about or {})}, captures=caps))
    key = _drive_key(built, student_sha or _student_sha(built, student), condition, profile)
    path = Path(parts) / f"drive-{key}.json" if parts else None
    if path is not None and path.exists():
        try:
            return read_json(path, what="drive part")
        except ValueError as exc:
            if log:
                log(f"drive part {path.name} not reused ({exc}); driving again")
    result = drive_profile(built, student, condition, profile, log=log)
    rec = {"passed": result.passed, "verdict": result.verdict,
           "lap_margins_m": [float(lap.margin_m) for lap in result.laps], "worst_cte_m": result.worst_cte_m,
           "worst_cte_after_1s_m": result.worst_cte_after_1s_m, "seconds": result.seconds}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, rec)
    return rec


def confirm_case(built, case: dict, parts=None, log=None, student=None) -> Confirmation | None:
    """Drive the witnesses of one certify case of ``built``'s student ``student`` (default
    ``case['model']``); None for a vacuous case (clear against clear: nothing to drive)."""
    from ..core.verdict import CERTIFIED

    if case.get("vacuous"):
        return None
    student, condition = student or case["model"], case["condition"]
    passed_at_one = _condition_passed(built, student, condition, parts, log)
    caps, sha = built.captures(), _student_sha(built, student)
    driven = []
    for cls, k in case["classes"].items():
        if cls in NOT_DRIVEN or "@" in cls:  # the condition itself, and windowed classes
            continue
        if case["verdict"] == CERTIFIED and cls not in CERTIFIED_DRIVEN:
            continue
        side = _worse_side(k)
        w = [float(v) for v in k[f"witness_{side}"]]
        single = cls == "square"
        rec = _drive(built, student, condition, None if single else w, w[0] if single else None,
                     parts, log, {"case": f"{student}/{condition}", "class": cls, "side": side},
                     caps, sha)
        driven.append(DrivenWitness(cls, side, min(w), max(w), w[0] if single else None,
                                    bool(rec["passed"]), float(rec["worst_cte_m"]),
                                    rec["worst_cte_after_1s_m"], str(rec.get("verdict", ""))))
    return Confirmation(student, condition, case["verdict"], passed_at_one, tuple(driven))


def confirm_cases(built, cases: list, parts=None, log=None, student=None) -> dict:
    """:func:`confirm_case` for every case; each case dict gains ``driven`` (its record, or
    None when vacuous). Returns ``{model/condition: Confirmation}``."""
    out = {}
    for c in cases:
        conf = confirm_case(built, c, parts, log, student)
        c["driven"] = None if conf is None else conf.as_dict()
        if conf is not None:
            out[f"{c['model']}/{c['condition']}"] = conf
    return out


from ..report.tables import BETWEEN_NOTE, driven_column  # noqa: E402 (the table's cells live in the report)

__all__ = ["BETWEEN_NOTE", "Confirmation", "DrivenWitness", "confirm_case", "confirm_cases",
           "driven_column"]
