"""The verdict vocabulary and its rules.

For one profile class, with certified bounds [U_lo, U_hi] on the road (or window) average
and exhibited values [L_lo, L_hi] from witnesses replayed on the real network:

* ``certified``: U_lo >= -tol and U_hi <= tol; no profile of the class leaves the band;
* ``violated``: a replayed witness leaves it (L_hi > tol or L_lo < -tol);
* ``inconclusive``: neither, with the gap closed as far as asked: tol lies between what is
  proved and what is shown, within the requested gap (or the pieces cannot be split finer);
* ``timeout``: neither, and the budget (pieces, seconds) ran out before the gap closed.

Beside each verdict a result records its VNN-COMP answer (:data:`VNNCOMP`), the word a
verifier of that competition gives for the query "is there a profile of the class that
leaves the band?": certified -> ``unsat`` (no counterexample to the tolerance property),
violated -> ``sat`` (the witness is one), inconclusive -> ``unknown``, timeout -> ``timeout``.

A bound that merely fails to certify is never called a violation. ``vacuous`` marks a case
whose family is a single point (clear against clear): its certificate is true but says
nothing.
"""
from __future__ import annotations

import math

CERTIFIED = "certified"
VIOLATED = "violated"
INCONCLUSIVE = "inconclusive"
TIMEOUT = "timeout"
VERDICTS = (CERTIFIED, VIOLATED, INCONCLUSIVE, TIMEOUT)
VNNCOMP = {CERTIFIED: "unsat", VIOLATED: "sat", INCONCLUSIVE: "unknown", TIMEOUT: "timeout"}


def vnncomp_status(verdict: str) -> str:
    """The VNN-COMP answer of a sensopt verdict (see :data:`VNNCOMP`)."""
    return VNNCOMP[verdict]


class SoundnessError(AssertionError):
    """An exhibited value lies outside a certified bound: a bug, never a result."""


def decide(cert_lo: float, cert_hi: float, exh_lo: float, exh_hi: float, tol: float,
           timed_out: bool = False) -> str:
    if exh_hi > cert_hi or exh_lo < cert_lo:
        raise SoundnessError(
            f"exhibited [{exh_lo:.6g}, {exh_hi:.6g}] escapes certified [{cert_lo:.6g}, {cert_hi:.6g}]"
        )
    if -tol <= cert_lo and cert_hi <= tol:
        return CERTIFIED
    if exh_hi > tol or exh_lo < -tol:
        return VIOLATED
    return TIMEOUT if timed_out else INCONCLUSIVE


def cte_verdict(certified_worst_m: float, budget_m: float, driven_leaves_lane: bool) -> str:
    """The CTE criterion's verdict (:mod:`sensopt.closedloop.cte`): certified when the certified
    worst |CTE| is within the lane budget; violated when a driven witness leaves the lane;
    inconclusive otherwise (a model's bound above the budget is never a violation)."""
    if certified_worst_m <= budget_m:
        return CERTIFIED
    return VIOLATED if driven_leaves_lane else INCONCLUSIVE


# ----- laps driven in the world ------------------------------------------------------------
# A lap verdict is reproducible when the lap's worst |CTE| keeps more than this from the
# budget. The float64 loop, re-driven under changed numeric paths (1 and 2 threads,
# ATEN_CPU_CAPABILITY default and avx2, oneDNN on and off and its ISA capped, MKL's
# COMPATIBLE path, OpenBLAS's Prescott and Nehalem kernels, numpy's SIMD dispatch off),
# moved no trace of a shipped lap by more than 1e-12 m over whole laps; 1e-6 m leaves a
# factor of 1e6 for CPUs not measured (docs/closedloop.md). Traces are stored to 1e-6 m.
REPRODUCIBILITY_MARGIN_M = 1e-6

PASS, FAIL, UNFINISHED = "pass", "fail", "unfinished"
WITHIN_MARGIN = "within reproducibility margin"


def lap_verdict(passed: bool, fail_step, margin: float,
                reproducibility: float = REPRODUCIBILITY_MARGIN_M) -> str:
    """The verdict of a lap from its outcome and its margin to the budget (m, signed): a
    lap whose worst |CTE| is within ``reproducibility`` of the budget is neither pass nor
    fail, whatever this run gave."""
    if not math.isfinite(margin) or abs(margin) <= reproducibility:
        return WITHIN_MARGIN
    if passed:
        return PASS
    return FAIL if fail_step is not None else UNFINISHED


def case_verdict(verdicts) -> str:
    """The verdict of several laps: fail if one fails beyond the margin, else within the
    reproducibility margin if one is, else unfinished if one is, else pass."""
    v = list(verdicts)
    for w in (FAIL, WITHIN_MARGIN, UNFINISHED):
        if w in v:
            return w
    return PASS


def driven_leaves_lane(record) -> bool:
    """Whether a driven record (a lap, or a witness's laps) left the lane beyond the
    reproducibility margin: it did not pass and is not within the margin."""
    return record.get("passed") is False and record.get("verdict") != WITHIN_MARGIN
