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

__all__ = ["AUTO_LIRPA_METHODS", "ENGINE_METHODS", "METHODS"]
