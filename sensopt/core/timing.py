"""Where the time goes: seconds and calls per stage, collected only when someone asks.

    with sensopt.stage_times() as t:
        sensopt.certify(net, caps)
    t.seconds["criterion"], t.calls["replay"], t.counts["split_pieces"]

Stages: ``bounds`` (bound_family), ``split`` (branch and bound re-bounding pieces; its
``split_pieces`` count is the pieces it made), ``criterion`` (every profile-class
maximisation), ``replay`` (float64 network evaluations of witness profiles). Outside a
``stage_times`` block the instrumented functions run untimed (one list test per call).
``since("refine", stage)`` is a stage's share after certify_case began branch and bound.
"""
from __future__ import annotations

import functools
import time
from collections import defaultdict
from contextlib import contextmanager

_ACTIVE: list = []


class StageTimes:
    """Seconds, calls and counts per stage, since the block began."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)
        self.counts = defaultdict(int)
        self.marks = {}  # phase name -> (seconds, calls) as they stood when the phase began

    def since(self, phase: str, stage: str) -> tuple:
        """(seconds, calls) of ``stage`` since the last :func:`mark` of ``phase``."""
        s0, c0 = self.marks.get(phase, ({}, {}))
        return self.seconds[stage] - s0.get(stage, 0.0), self.calls[stage] - c0.get(stage, 0)

    def as_dict(self) -> dict:
        return {"seconds": dict(self.seconds), "calls": dict(self.calls), "counts": dict(self.counts)}


@contextmanager
def stage_times():
    """Collect the stage times of everything run inside the block (blocks may nest)."""
    rec = StageTimes()
    _ACTIVE.append(rec)
    try:
        yield rec
    finally:
        _ACTIVE.remove(rec)


def timed(stage: str):
    """Decorator: count ``fn``'s calls and wall time under ``stage`` while a block collects.
    A call made inside another call of the same stage is not counted twice."""
    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kw):
            if not _ACTIVE or _inside.get(stage):
                return fn(*args, **kw)
            _inside[stage] = True
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                _inside[stage] = False
                dt = time.perf_counter() - t0
                for rec in _ACTIVE:
                    rec.seconds[stage] += dt
                    rec.calls[stage] += 1
        return inner
    return wrap


_inside: dict = {}


def mark(phase: str) -> None:
    """Note that ``phase`` begins (e.g. certify_case's branch and bound, ``refine``)."""
    for rec in _ACTIVE:
        rec.marks[phase] = (dict(rec.seconds), dict(rec.calls))


def count(name: str, n: int) -> None:
    """Add ``n`` to the count ``name`` of every collecting block."""
    for rec in _ACTIVE:
        rec.counts[name] += int(n)


__all__ = ["StageTimes", "count", "mark", "stage_times", "timed"]
