"""The checks every result record passes on reading: each declared field's JSON type, and the
self-check, that a certificate agrees with itself (see :mod:`sensopt.results.records`).

``check_value`` reads one declared field as its kind (``string``, ``boolean``, ``integer``,
``number``, ``pair`` [lo, hi], ``profile`` (strengths in [0, 1]), ``object``, ``array``,
``KIND|null``); ``declared_fields`` splits a record into its declared fields, checked, and
every other field. ``check_class``, ``check_case`` and ``check_tol`` are the self-check of a
class, a case and a result's tol; a contradiction is an :class:`InconsistentResult`,
numbers compared to :data:`REL_TOL` (relative). :class:`FrozenMap` is the read-only mapping
records hold (picklable, so a worker process can return a record).
"""
from __future__ import annotations

import math
from collections.abc import Mapping

from ..core.errors import SensoptError
from ..core.verdict import CERTIFIED, TIMEOUT, VERDICTS, VNNCOMP, SoundnessError, decide
from ..vehicle.inputs import ToleranceError, ToleranceInputs, linear_tolerance


class ResultError(SensoptError, ValueError):
    """A result file that is not one this sensopt reads: one line naming the field."""


class InconsistentResult(ResultError):
    """A certificate whose fields contradict each other (a verdict its bounds do not give,
    lo > hi, a tol that is not its tolerance inputs' ...): one line naming the field."""


#: relative tolerance of the self-check's comparisons of recorded and recomputed numbers
REL_TOL = 1e-9

NUM, PAIR, PROFILE = "number", "pair", "profile"


class FrozenMap(Mapping):
    """A read-only mapping in the order it was given (a record's fields as written). Unlike
    ``types.MappingProxyType`` it pickles, so records cross to and from worker processes."""

    __slots__ = ("_d",)

    def __init__(self, items=()):
        object.__setattr__(self, "_d", dict(items))

    def __getitem__(self, key):
        return self._d[key]

    def __iter__(self):
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __repr__(self) -> str:
        return f"FrozenMap({self._d!r})"

    def __setattr__(self, name, value):
        raise AttributeError("a FrozenMap is read-only")

    def __reduce__(self):
        return FrozenMap, (self._d,)


def frozen(d) -> FrozenMap:
    return d if isinstance(d, FrozenMap) else FrozenMap(d)


def ordered(values: dict, keys: tuple) -> dict:
    """``values`` in the order of ``keys`` (the order a record was read or made in), every
    value that ``keys`` does not name after them, in its own order."""
    out = {k: values[k] for k in keys if k in values}
    out.update((k, v) for k, v in values.items() if k not in out)
    return out


def check_verdict(where: str, got: dict) -> None:
    """The verdict is one of VERDICTS and a recorded vnncomp_status one of VNN-COMP's words;
    the word is derived from the verdict (popped here, written back by to_dict), as gap is."""
    v = got["verdict"]
    if v not in VERDICTS:
        raise ResultError(f"{where}: verdict {v!r} is none of {', '.join(VERDICTS)}")
    word = got.pop("vnncomp_status", None)
    if word is not None and word not in VNNCOMP.values():
        raise ResultError(f"{where}: vnncomp_status {word!r} is none of {', '.join(VNNCOMP.values())}")


def check_value(where: str, name: str, kind: str, v):
    """``v`` as the declared ``kind``; a ResultError naming ``where.name`` otherwise."""
    at = f"{where}: {name}"
    if kind.endswith("|null"):
        if v is None:
            return None
        kind = kind[:-5]
    if kind == "string":
        if not isinstance(v, str):
            raise ResultError(f"{at} must be text, got {v!r}")
        return v
    if kind == "boolean":
        if not isinstance(v, bool):
            raise ResultError(f"{at} must be true or false, got {v!r}")
        return v
    if kind == "integer":
        if isinstance(v, bool) or not isinstance(v, int):
            raise ResultError(f"{at} must be a whole number, got {v!r}")
        return v
    if kind == NUM:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ResultError(f"{at} must be a finite number, got {v!r}")
        return float(v)
    if kind == PAIR:
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise ResultError(f"{at} must be [lo, hi], got {v!r}")
        lo, hi = (check_value(where, f"{name}[{i}]", NUM, x) for i, x in enumerate(v))
        return (lo, hi)
    if kind == PROFILE:
        if not isinstance(v, (list, tuple)):
            raise ResultError(f"{at} must be a list of strengths, got {type(v).__name__}")
        out = tuple(check_value(where, f"{name}[{i}]", NUM, x) for i, x in enumerate(v))
        if any(not 0.0 <= s <= 1.0 for s in out):
            raise ResultError(f"{at}: a strength outside [0, 1]")
        return out
    if kind == "object":
        if not isinstance(v, dict):
            raise ResultError(f"{at} must be a record, got {v!r}")
        return v
    if kind == "array":
        if not isinstance(v, (list, tuple)):
            raise ResultError(f"{at} must be a list, got {v!r}")
        return v
    raise AssertionError(kind)


def declared_fields(where: str, d, declared: dict) -> tuple[dict, dict]:
    """(declared fields checked, every other field) of record ``d``."""
    if not isinstance(d, dict):
        raise ResultError(f"{where}: not a record")
    got = {}
    for name, (kind, required) in declared.items():
        if name not in d:
            if required:
                raise ResultError(f"{where}: no field {name!r}")
            continue
        got[name] = check_value(where, name, kind, d[name])
    return got, {k: v for k, v in d.items() if k not in declared}



# ----- the self-check: a certificate agrees with itself ---------------------------------------
def close(a: float, b: float, abs_tol: float = 1e-15) -> bool:
    return abs(a - b) <= REL_TOL * max(abs(a), abs(b)) + abs_tol


def is_num(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def _over_tol(rel, base, tol: float) -> bool:
    """``rel`` is ``base / tol``: numbers, lists of them (element by element) or both None."""
    if rel is None or base is None:
        return rel is None and base is None
    if isinstance(base, (list, tuple)):
        return (isinstance(rel, (list, tuple)) and len(rel) == len(base)
                and all(_over_tol(r, b, tol) for r, b in zip(rel, base)))
    return is_num(rel) and is_num(base) and close(rel, base / tol)


def relative_columns(where: str, record: Mapping, tol: float) -> None:
    """Every ``X_rel`` field of ``record`` whose ``X`` it records is ``X / tol``."""
    for key, rel in record.items():
        base = key[:-4]
        if key.endswith("_rel") and base in record and not _over_tol(rel, record[base], tol):
            raise InconsistentResult(f"{where}: {key} {rel!r} is not {base} / tol "
                                     f"({base} {record[base]!r}, tol {tol!r})")


def check_strength(where: str, name: str, v) -> None:
    if v is not None and not (is_num(v) and 0.0 <= v <= 1.0):
        raise InconsistentResult(f"{where}: {name} {v!r} is not a strength in [0, 1]")


def check_class(where: str, got: dict, other: dict, tol: float) -> None:
    """A class's bounds, verdict and derived fields agree (``got``: its declared fields)."""
    (lo, hi), (elo, ehi) = got["certified"], got["exhibited"]
    for which, (a, b) in (("certified", (lo, hi)), ("exhibited", (elo, ehi))):
        if a > b:
            raise InconsistentResult(f"{where}: {which} lo {a!r} exceeds hi {b!r}")
    status = got.get("status")
    timed_out = "budget" in status if status is not None else got["verdict"] == TIMEOUT
    try:
        want = decide(lo, hi, elo, ehi, tol, timed_out)
    except SoundnessError:
        raise InconsistentResult(f"{where}: exhibited [{elo!r}, {ehi!r}] lies outside certified "
                                 f"[{lo!r}, {hi!r}]") from None
    if got["verdict"] != want:
        raise InconsistentResult(f"{where}: verdict {got['verdict']!r}, but its certified [{lo!r}, {hi!r}] "
                                 f"and exhibited [{elo!r}, {ehi!r}] at tol {tol!r} give {want!r}"
                                 + (" (a side's status is budget)" if timed_out and status is not None else ""))
    gap = max(hi - ehi, elo - lo)
    if "gap" in got and not close(got["gap"], gap):
        raise InconsistentResult(f"{where}: gap {got['gap']!r} is not certified minus exhibited ({gap!r})")
    rel = {k: v for k, v in got.items() if k.endswith("_rel")}  # declared, in units of tol
    relative_columns(where, {**other, **rel, "certified": [lo, hi], "exhibited": [elo, ehi], "gap": gap}, tol)
    check_strength(where, "s_star", got.get("s_star"))
    for name in ("s_star_lo", "s_star_hi"):
        check_strength(where, name, other.get(name))


def check_case(where: str, got: dict, classes: dict, other: dict) -> None:
    """A case's poses, verdict and derived fields agree with its classes (its tol is checked
    before its classes are read)."""
    t = got["tol"]
    P = got.get("poses")
    if P is not None and P < 1:
        raise InconsistentResult(f"{where}: poses {P!r}: a case has at least one pose")
    for name, k in classes.items():
        for side in ("witness_lo", "witness_hi"):
            w = getattr(k, side)
            if P is not None and w and len(w) != P:
                raise InconsistentResult(f"{where}: class {name!r}: {side} has {len(w)} strengths for "
                                         f"{P} poses")
    tri = classes.get("triangle")
    want = tri.verdict if tri is not None else CERTIFIED  # no triangle: a vacuous case
    if got["verdict"] != want:
        raise InconsistentResult(f"{where}: verdict {got['verdict']!r} is not its "
                                 + ("triangle class's" if tri is not None else "vacuous family's")
                                 + f" ({want!r})")
    relative_columns(where, other, t)
    cal = other.get("lap_mean_calibrated")
    if isinstance(cal, dict) and "verdict" in cal and tri is not None:
        at = check_value(f"{where}: lap_mean_calibrated", "tol", NUM, cal.get("tol"))
        if not at > 0:
            raise InconsistentResult(f"{where}: lap_mean_calibrated: tol {at!r} is not positive")
        again = decide(*tri.certified, *tri.exhibited, at)
        if cal["verdict"] != again:
            raise InconsistentResult(f"{where}: lap_mean_calibrated: verdict {cal['verdict']!r}, but the "
                                     f"triangle class at tol {at!r} gives {again!r}")


def tolerance_inputs(provenance: Mapping, where: str = "") -> ToleranceInputs:
    at = f"{where}: " if where else ""
    params = provenance.get("parameters")
    rec = params.get("tolerance_inputs") if isinstance(params, Mapping) else None
    if not isinstance(rec, Mapping):
        raise ResultError(f"{at}no provenance.parameters.tolerance_inputs: the inputs its verdicts "
                          "were judged with are unknown")
    try:
        return ToleranceInputs(**rec)
    except (TypeError, ToleranceError) as e:
        raise ResultError(f"{at}provenance.parameters.tolerance_inputs: {e}") from None


def check_tol(where: str, tol: float, provenance: Mapping) -> None:
    """The result's tol is the one its recorded tolerance inputs give (and its recorded
    parameters.tol, when there is one)."""
    want = linear_tolerance(tolerance_inputs(provenance, where))
    if not close(tol, want):
        raise InconsistentResult(f"{where}: tol {tol!r} is not the tol of its tolerance inputs ({want!r}; "
                                 "provenance.parameters.tolerance_inputs)")
    recorded = provenance["parameters"].get("tol")
    if recorded is not None and not (is_num(recorded) and close(recorded, tol)):
        raise InconsistentResult(f"{where}: provenance.parameters.tol {recorded!r} is not the result's tol {tol!r}")
