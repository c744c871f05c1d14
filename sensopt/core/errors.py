"""The one base of every error sensopt reports in one line.

Each stage keeps its own class (``CapturesError``, ``NetworkError``, ``ResultError``, ...) so
a caller can catch what it expects; all of them are :class:`SensoptError`, so a caller (and
the command line, which exits 2 on one) can catch any of them. Most are also
``ValueError``: bad input. :class:`SoundnessError` is not: it means sensopt itself is wrong.
"""
from __future__ import annotations


class SensoptError(Exception):
    """An error sensopt explains in one line: bad input, an unwritable output, a solver
    that gave no answer."""


__all__ = ["SensoptError"]
