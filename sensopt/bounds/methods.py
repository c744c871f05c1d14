"""The bound methods' names: the vocabulary the options, the command line and the engine share.

Light on purpose (no torch): ``sensopt.certification.options`` checks a method against it
when a record is made, and the command line lists it in ``--help``.
"""
from __future__ import annotations

#: bound methods of the engine (crown.py): crown, forward, alpha, fast
ENGINE_METHODS = ("crown", "forward", "alpha", "fast")
#: auto_LiRPA's, an optional back end (auto_lirpa.py)
AUTO_LIRPA_METHODS = ("auto_lirpa_crown", "auto_lirpa_alpha")
METHODS = ENGINE_METHODS + AUTO_LIRPA_METHODS

#: the method branch and bound bounds a split piece's children with, when not the case's own.
#: A child keeps whatever of its parent's bound is tighter, and on the highway students
#: ``fast`` children of ``crown`` parents needed as many splits as ``crown`` children (3,872
#: pieces against 3,854 on mixed-trained/low_sun) at 0.7x the time: crown's intermediate
#: backward passes pay on a parent's wide piece, and on its halves the forward chain is
#: nearly as tight.
REFINE_METHODS = {"crown": "fast"}


def refine_method(method: str) -> str:
    """The method children of split pieces are bounded with under ``method``."""
    return REFINE_METHODS.get(method, method)


__all__ = ["AUTO_LIRPA_METHODS", "ENGINE_METHODS", "METHODS", "REFINE_METHODS", "refine_method"]
