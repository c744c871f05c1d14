"""The verdict vocabulary and its rules.

* ``certified``: the certified bounds on the road average lie within [-tol, tol];
* ``violated``: a witness profile, replayed on the real network in float64, leaves it;
* ``not certified``: neither; the bound is too loose to decide, or the truth lies between.

A bound that merely fails to certify is never called a violation. ``vacuous`` marks a case
whose family is a single point (clear against clear): its certificate is true but says
nothing.
"""
from __future__ import annotations

CERTIFIED = "certified"
NOT_CERTIFIED = "not certified"
VIOLATED = "violated"
VERDICTS = (CERTIFIED, NOT_CERTIFIED, VIOLATED)


class SoundnessError(AssertionError):
    """An exhibited value lies outside a certified bound: a bug, never a result."""


def decide(cert_lo: float, cert_hi: float, exh_lo: float, exh_hi: float, tol: float) -> str:
    if exh_hi > cert_hi or exh_lo < cert_lo:
        raise SoundnessError(
            f"exhibited [{exh_lo:.6g}, {exh_hi:.6g}] escapes certified [{cert_lo:.6g}, {cert_hi:.6g}]"
        )
    if -tol <= cert_lo and cert_hi <= tol:
        return CERTIFIED
    if exh_hi > tol or exh_lo < -tol:
        return VIOLATED
    return NOT_CERTIFIED
