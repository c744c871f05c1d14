"""Where the time goes: seconds and calls per stage, collected only when someone asks.

    with sensopt.stage_times() as t:
        sensopt.certify(net, caps)
    t.seconds["criterion"], t.calls["replay"], t.counts["split_pieces"]

Stages: ``bounds`` (bound_family), ``split`` (branch and bound re-bounding pieces; its
``split_pieces`` count is the pieces it made), ``criterion`` (every profile-class
maximisation), ``replay`` (float64 network evaluations of witness profiles). Outside a
``stage_times`` block the instrumented functions run untimed (one list test per call).
``since("refine", stage)`` is a stage's share after certify_case began branch and bound.

certify_case collects its own case's stages (:meth:`StageTimes.summary`) into its
``timings["stages"]``; :func:`format_stages` is the line ``sensopt -v`` prints of them and
:func:`add_stages` sums several cases'.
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

    def summary(self, total: float) -> dict:
        """Plain numbers of every stage of :data:`STAGES` (zero when it did not run), with
        ``other``: what of ``total`` seconds no stage accounts for (never below zero)."""
        seconds = {s: float(self.seconds.get(s, 0.0)) for s in STAGES}
        seconds["other"] = max(0.0, float(total) - sum(seconds.values()))
        return {"seconds": seconds, "calls": {s: int(self.calls.get(s, 0)) for s in STAGES},
                "counts": {k: int(v) for k, v in self.counts.items()}}


#: the instrumented stages, in the order a case meets them
STAGES = ("bounds", "split", "criterion", "replay")


def _number(d, key) -> float:
    v = d.get(key, 0) if hasattr(d, "get") else 0
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else 0.0


def add_stages(summaries) -> dict:
    """The sum of several :meth:`StageTimes.summary` records (e.g. every case of a study);
    records that are not mappings (a case without stage times) are left out."""
    out = {"seconds": {s: 0.0 for s in STAGES + ("other",)}, "calls": {s: 0 for s in STAGES}, "counts": {}}
    for rec in summaries:
        if not hasattr(rec, "get"):
            continue
        for part in ("seconds", "calls", "counts"):
            got = rec.get(part)
            for k in (got.keys() if hasattr(got, "keys") else ()):
                v = _number(got, k)
                out[part][k] = out[part].get(k, 0) + (v if part == "seconds" else int(v))
    return out


def format_stages(rec) -> str:
    """One line of a summary: ``bounds 2.1 s, split 3.0 s (1,204 pieces), criterion 0.4 s,
    replay 0.3 s, other 0.2 s``."""
    seconds = rec.get("seconds") if hasattr(rec, "get") else None
    if not hasattr(seconds, "get"):
        return "not recorded"
    pieces = int(_number(rec.get("counts") or {}, "split_pieces"))
    parts = []
    for s in STAGES + ("other",):
        text = f"{s} {_number(seconds, s):.1f} s"
        if s == "split":
            text += f" ({pieces:,} pieces)"
        parts.append(text)
    return ", ".join(parts)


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


__all__ = ["STAGES", "StageTimes", "add_stages", "count", "format_stages", "mark", "stage_times", "timed"]
