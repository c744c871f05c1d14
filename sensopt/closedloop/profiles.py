"""Strength profiles along a world study's route: what ``world drive --profile`` drives.

A :class:`Profile` is a constant, a witness of a certify result (``RESULT.json:CASE:CLASS
[:lo|:hi]``, read and self-checked by :func:`sensopt.results.records.read_result`, placed at
the captured poses' stations) or a CSV ``station,s``; between knots it is interpolated in
route station and wrapped round the closed route (each loop of a tour on its own knots).
:func:`parse_profile_spec` reads a spec; every bad input is one line (:class:`DriveError`).
See :mod:`sensopt.closedloop.drive` for how one is driven.
"""
from __future__ import annotations

import csv
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import SensoptError
from ..core.names import one_line, safe_text
from ..core.params import TEXT_CAP, read_input_text
from ..core.provenance import file_sha256
from ..results.records import ResultError, read_result


class DriveError(SensoptError, ValueError):
    """A profile, student, condition or study that cannot be driven (one line)."""

    def __init__(self, message: str):
        super().__init__(one_line(message))




def _world_spec(built):
    spec = getattr(getattr(built, "config", None), "spec", None)
    if not hasattr(spec, "route") or not hasattr(spec, "loop"):
        name = getattr(getattr(built, "config", None), "name", "?")
        raise DriveError(f"study {name!r} is not a world study (it has no route to drive)")
    return spec


def _wrap(station, length: float) -> np.ndarray:
    """Stations modulo the route length, in [0, length) (np.mod can round up to length)."""
    st = np.mod(np.asarray(station, dtype=np.float64), length)
    return np.where(st >= length, 0.0, st)


def _strength(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise DriveError(f"{where}: s must be a number, got {value!r}")
    v = float(value)
    if math.isnan(v):
        raise DriveError(f"{where}: s is NaN")
    if not 0.0 <= v <= 1.0:
        raise DriveError(f"{where}: s = {v!r} lies outside [0, 1]")
    return v


@dataclass(frozen=True)
class Profile:
    """A strength profile along the route: ``s_at(stations) -> s`` in [0, 1].

    ``kind`` is ``constant`` (``value``), ``witness`` or ``csv``: knots ``stations`` (m, in
    [0, length), strictly increasing) with strengths ``values``, interpolated linearly in
    station and wrapped around the closed route of ``length`` m (from the last knot to the
    first one plus ``length``); one knot is a constant. At a knot's station ``s_at`` returns
    that knot's value exactly. ``source``: where it came from (path, sha256, case, class,
    side) for provenance.

    A study that drives its loop both ways has a *tour* of several loops (``loops``: their
    lengths, summing to ``length``; :class:`.roads.Tour`): stations are tour stations, and
    each loop is interpolated and wrapped on its own knots (every loop needs one).
    """

    spec: str
    kind: str
    value: float | None = None
    stations: tuple = ()
    values: tuple = ()
    length: float | None = None
    source: dict = field(default_factory=dict, compare=False)
    loops: tuple = ()  # the tour's loop lengths; () is one loop of ``length``

    def __post_init__(self):
        if self.kind not in ("constant", "witness", "csv"):
            raise DriveError(f"profile kind must be constant, witness or csv, got {self.kind!r}")
        if self.kind == "constant":
            _strength(self.value, "profile")
            return
        t = np.asarray(self.stations, dtype=np.float64)
        v = np.asarray(self.values, dtype=np.float64)
        if t.ndim != 1 or t.shape != v.shape or t.size == 0:
            raise DriveError(f"profile {self.spec!r}: needs as many stations as strengths, at least one")
        if self.length is None or not (math.isfinite(self.length) and self.length > 0):
            raise DriveError(f"profile {self.spec!r}: needs the route length")
        if not (np.all(np.isfinite(t)) and np.all((t >= 0) & (t < self.length)) and np.all(np.diff(t) > 0)):
            raise DriveError(f"profile {self.spec!r}: knot stations must be strictly increasing "
                             f"in [0, {self.length})")
        if np.any(np.isnan(v)) or np.any((v < 0) | (v > 1)):
            raise DriveError(f"profile {self.spec!r}: strengths must lie in [0, 1]")
        loops = tuple(float(x) for x in self.loops) or (float(self.length),)
        if abs(sum(loops) - self.length) > 1e-9 * self.length or min(loops) <= 0:
            raise DriveError(f"profile {self.spec!r}: loop lengths {loops} do not sum to {self.length}")
        starts = np.concatenate([[0.0], np.cumsum(loops)[:-1]])
        pieces = []
        for a, L in zip(starts, loops):
            m = (t >= a) & (t < a + L)
            if not m.any():
                raise DriveError(f"profile {self.spec!r}: no knot on the tour's loop [{a:g}, {a + L:g}) m")
            tk, vk = t[m], v[m]
            # the closed loop: its last knot again one length before its first, the first one after
            pieces.append((a, L, np.concatenate([[tk[-1] - L], tk, [tk[0] + L]]),
                           np.concatenate([[vk[-1]], vk, [vk[0]]])))
        object.__setattr__(self, "_pieces", tuple(pieces))

    def s_at(self, station) -> np.ndarray:
        """Strength at (tour) stations (any shape, m; taken modulo the tour length)."""
        q = np.asarray(station, dtype=np.float64)
        if self.kind == "constant":
            return np.full(q.shape, float(self.value))
        q = _wrap(q, self.length)
        out = np.empty(q.shape)
        for a, L, t, v in self._pieces:
            m = (q >= a) & (q < a + L)
            if not m.any():
                continue
            x = q[m]
            j = np.clip(np.searchsorted(t, x, side="right") - 1, 0, len(t) - 2)
            w = (x - t[j]) / (t[j + 1] - t[j])
            out[m] = v[j] + w * (v[j + 1] - v[j])  # exactly v[j] at a knot (w = 0), between equal knots
        return np.clip(out, 0.0, 1.0)

    def describe(self) -> str:
        if self.kind == "constant":
            return f"constant s = {self.value:g}"
        lo, hi = min(self.values), max(self.values)
        if self.kind == "witness":
            src = self.source
            return (f"witness ({src.get('side')}) of class {safe_text(src.get('class'))} in case "
                    f"{safe_text(src.get('case'))} of {safe_text(src.get('path'))}: "
                    f"{len(self.values)} poses, s in [{lo:.4g}, {hi:.4g}]")
        return (f"CSV {safe_text(self.source.get('path'))}: {len(self.values)} knots, "
                f"s in [{lo:.4g}, {hi:.4g}]")

    def as_dict(self) -> dict:
        d = {"spec": self.spec, "kind": self.kind, "description": self.describe()}
        if self.kind == "constant":
            d["value"] = self.value
        else:
            d.update(stations=list(self.stations), values=list(self.values), length_m=self.length)
            if len(self.loops) > 1:
                d["loops_m"] = list(self.loops)
        d["source"] = dict(self.source)
        return d


def _file_sha256(path: Path) -> str:
    return file_sha256(path)


def _split_result_spec(spec: str):
    """(path, rest) of ``PATH:CASE:CLASS...``: the shortest prefix before a ':' that is a
    file (so a path may hold ':'), else the text before the first ':'."""
    cuts = [i for i, ch in enumerate(spec) if ch == ":"]
    for i in cuts:
        if Path(spec[:i]).is_file():
            return spec[:i], spec[i + 1:]
    return spec[: cuts[0]], spec[cuts[0] + 1:]


def _read_csv_profile(spec: str, path: Path, tour) -> Profile:
    where = str(path)
    # a regular file within the text cap, checked before reading (a FIFO or /dev/zero is one line)
    text = read_input_text(path, "profile table", TEXT_CAP, lambda problem: DriveError(f"profile {where}: {problem}"))
    rows = [(n, r) for n, r in enumerate(csv.reader(text.splitlines()), start=1)
            if r and any(c.strip() for c in r)]
    if not rows:
        raise DriveError(f"profile {where}: empty CSV (need a header 'station,s' and at least one row)")
    n0, head = rows[0]
    if [c.strip().lower() for c in head] != ["station", "s"]:
        raise DriveError(f"profile {where}:{n0}: the header must be 'station,s', got {','.join(head)!r}")
    if len(rows) == 1:
        raise DriveError(f"profile {where}: no rows after the header (need at least one)")
    st, sv = [], []
    for n, r in rows[1:]:
        if len(r) != 2:
            raise DriveError(f"profile {where}:{n}: need two fields station,s, got {len(r)}")
        try:
            a, b = float(r[0]), float(r[1])
        except ValueError:
            raise DriveError(f"profile {where}:{n}: not numeric: {','.join(r)!r}") from None
        if not math.isfinite(a):
            raise DriveError(f"profile {where}:{n}: station {r[0].strip()!r} is not finite")
        sv.append(_strength(b, f"profile {where}:{n}"))
        if st and not a > st[-1]:
            raise DriveError(f"profile {where}:{n}: stations must be strictly increasing "
                             f"({a:g} m after {st[-1]:g} m)")
        st.append(a)
    length = tour.length
    if len(tour.routes) > 1 and (st[0] < 0 or st[-1] >= length):
        raise DriveError(f"profile {where}: stations are tour stations in [0, {length:g}) m on a study "
                         f"that drives {', '.join(tour.directions)} (the loops one after the other), "
                         f"got [{st[0]:g}, {st[-1]:g}]")
    if st[-1] - st[0] >= length:
        raise DriveError(f"profile {where}: the stations span {st[-1] - st[0]:g} m, not less than the "
                         f"route length {length:g} m (the profile would overlap itself round the loop)")
    t = _wrap(st, length)
    order = np.argsort(t, kind="stable")
    return Profile(spec, "csv", stations=tuple(float(t[i]) for i in order),
                   values=tuple(sv[i] for i in order), length=float(length),
                   source={"path": where, "sha256": _file_sha256(path), "rows": len(st)},
                   loops=tour.lengths if len(tour.routes) > 1 else ())


def _read_witness_profile(spec: str, path_text: str, rest: str, built, trust_edited: bool) -> Profile:
    path = Path(path_text)
    where = str(path)
    if not path.is_file():
        raise DriveError(f"profile {spec!r}: no such result file {where!r}")
    try:
        result = read_result(path, trust_edited=trust_edited)
    except ResultError as exc:
        raise DriveError(f"profile: {exc}") from None
    case_name, sep, cls_text = rest.partition(":")
    if not sep or not case_name or not cls_text:
        raise DriveError(f"profile {spec!r}: a result profile is RESULT.json:MODEL/CONDITION:CLASS[:lo|:hi]")
    case = next((c for c in result.cases if c.name == case_name), None)
    if case is None:
        have = ", ".join(safe_text(c.name) for c in result.cases) or "none"
        raise DriveError(f"profile {where}: no case {case_name!r} (cases: {have})")
    classes = case.classes
    side = None
    if cls_text in classes:
        cls = cls_text
    else:
        base, _, tail = cls_text.rpartition(":")
        if base in classes and tail in ("lo", "hi"):
            cls, side = base, tail
        elif base in classes:
            raise DriveError(f"profile {spec!r}: unknown side {tail!r} of class {base!r} (use lo or hi)")
        else:
            have = ", ".join(safe_text(k) for k in classes) or "none"
            raise DriveError(f"profile {where}: case {case_name!r} has no class {cls_text!r} (classes: {have})")
    k = classes[cls]
    exh_lo, exh_hi = k.exhibited
    if side is None:
        side = "hi" if abs(exh_hi) >= abs(exh_lo) else "lo"
    witness = list(k.witness_hi if side == "hi" else k.witness_lo)
    if not witness:
        raise DriveError(f"profile {where}: class {cls!r} of case {case_name!r} has no witness_{side}")
    if (case.poses if case.poses is not None else len(witness)) != len(witness):
        raise DriveError(f"profile {where}: case {case_name!r} records {case.poses} poses but its "
                         f"witness has {len(witness)}")
    recorded = dict(result.provenance)
    for key in ("inputs", "captures", "sha256"):
        recorded = recorded.get(key) if isinstance(recorded, dict) else None
    return witness_profile(built, witness, spec, recorded, {
        "path": where, "sha256": _file_sha256(path), "case": case_name, "class": cls, "side": side,
        "exhibited": [exh_lo, exh_hi], "verdict": k.verdict, "trusted_edited": bool(trust_edited)})


def witness_profile(built, witness, spec: str, captures_sha256=None, source=None, captures=None) -> Profile:
    """The profile of a witness (one strength per captured pose of ``built``), placed at the
    captured poses' stations; ``captures_sha256``, when given, must be the study's.
    ``captures``: the study's captures when the caller has read them already."""
    caps = captures if captures is not None else built.captures()
    where = str(spec)
    if len(witness) != caps.P:
        raise DriveError(f"profile {where}: the witness has {len(witness)} poses but the study's "
                         f"captures have {caps.P} (certified with --stride or on other captures?)")
    values = [_strength(v, f"profile {where}: witness[{i}]") for i, v in enumerate(witness)]
    if captures_sha256 is not None and str(captures_sha256) != caps.sha256:
        raise DriveError(f"profile {where}: certified on other captures (sha256 {str(captures_sha256)[:12]}...) "
                         f"than the study's ({caps.sha256[:12]}...)")
    if caps.station is None:
        raise DriveError(f"study {built.config.name!r}: its captures have no stations to place a witness on")
    tour = built.config.spec.tour
    t = _wrap(caps.station, tour.length)
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(t[order]) <= 0):
        raise DriveError(f"study {built.config.name!r}: two captured poses share a station")
    return Profile(spec, "witness", stations=tuple(float(t[i]) for i in order),
                   values=tuple(values[i] for i in order), length=float(tour.length),
                   source=dict(source or {}, captures_sha256=caps.sha256),
                   loops=tour.lengths if len(tour.routes) > 1 else ())


def parse_profile_spec(spec, built, trust_edited: bool = False) -> Profile:
    """The profile a ``--profile`` SPEC names, for the world study ``built``.

    A number in [0, 1] (constant), ``result.json:MODEL/CONDITION:CLASS[:lo|:hi]`` (a certify
    witness) or a CSV file ``station,s``. One-line :class:`DriveError` for anything else.
    """
    if isinstance(spec, Profile):
        return spec
    if isinstance(spec, bool) or isinstance(spec, numbers.Real):
        return Profile(str(spec), "constant", value=_strength(spec, "profile"))
    if not isinstance(spec, str) or not spec.strip():
        raise DriveError(f"profile must be a number in [0, 1], RESULT.json:CASE:CLASS or a CSV file, got {spec!r}")
    _world_spec(built)
    text = spec.strip()
    try:
        number = float(text)
    except ValueError:
        number = None
    if number is not None:
        return Profile(text, "constant", value=_strength(number, f"profile {text!r}"))
    if Path(text).is_file():
        if text.lower().endswith(".json"):
            raise DriveError(f"profile {text!r}: a result file needs its case and class: "
                             f"{text}:MODEL/CONDITION:CLASS[:lo|:hi]")
        return _read_csv_profile(text, Path(text), built.config.spec.tour)
    if ":" in text:
        path, rest = _split_result_spec(text)
        return _read_witness_profile(text, path, rest, built, trust_edited)
    if text.lower().endswith(".csv"):
        raise DriveError(f"profile {text}: no such file")
    raise DriveError(f"profile {text!r}: not a number in [0, 1], an existing CSV file or "
                     f"RESULT.json:MODEL/CONDITION:CLASS")


__all__ = ["DriveError", "Profile", "parse_profile_spec", "witness_profile"]
