"""VNN-LIB text: the two property files of an exported piece, and a reader for them.

VNN-LIB (the VNN-COMP property format, a subset of SMT-LIB) names the network's inputs
``X_0, X_1, ...`` and outputs ``Y_0, Y_1, ...`` in flattened order and states, by the
competition's convention, the *unsafe* set: a verifier answers ``unsat`` when no input in
the box reaches it (the property holds) and ``sat`` with a counterexample otherwise.

An exported piece has one input (the strength s) and one output, so a property is an
input box ``s_lo <= X_0 <= s_hi`` and a condition on ``Y_0``:

* :func:`query` -- the VNN-COMP query: ``Y_0 <= lo' or Y_0 >= hi'`` with ``lo'``, ``hi'``
  one float64 step outside the widened bound [lo, hi]; ``unsat`` re-proves sensopt's bound
  (to that step), and any ``sat`` counterexample lies strictly outside [lo, hi]: a real
  refutation, not a tie at the boundary.
* :func:`claim` -- the bound itself, ``lo <= Y_0 <= hi``, for tools that read a property
  as a post-condition to prove for every input in the box.

Numbers are written positionally with the fewest digits that read back as the same
float64 (``float(text) == value``), never with an exponent; negative numbers are written
``-0.5`` as VNN-COMP files do, not ``(- 0.5)``.
"""
from __future__ import annotations

import math
import re

import numpy as np

from ..core.errors import SensoptError


class VnnlibError(SensoptError, ValueError):
    """A VNN-LIB text this reader does not understand (one line)."""


def number(x: float) -> str:
    """``x`` in plain decimal, exact on reading back as float64 (shortest such digits)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"VNN-LIB has no spelling for {x!r}")
    text = np.format_float_positional(x, unique=True, trim="0")
    if float(text) != x:  # the contract of unique=True; checked, never assumed
        raise AssertionError(f"{x!r} written as {text} does not read back")
    return text


def _header(comments) -> list:
    return [f"; {line}" if line else ";" for line in comments]


def _box(s_lo: float, s_hi: float) -> list:
    return ["(declare-const X_0 Real)", "(declare-const Y_0 Real)", "",
            "; the input box: the certified piece of s",
            f"(assert (>= X_0 {number(s_lo)}))", f"(assert (<= X_0 {number(s_hi)}))", ""]


def query(s_lo: float, s_hi: float, lo: float, hi: float, comments=(),
          unsafe: str = "outside the certified bound (unsat = the bound holds)") -> str:
    """The VNN-COMP query: some s in the box with Y_0 <= lo or Y_0 >= hi (the caller
    passes lo, hi already one step outside the claimed bound); ``unsafe`` says what that is."""
    return "\n".join(_header(comments) + _box(s_lo, s_hi) + [
        f"; the unsafe set: {unsafe}",
        f"(assert (or (and (<= Y_0 {number(lo)})) (and (>= Y_0 {number(hi)}))))", ""])


def claim(s_lo: float, s_hi: float, lo: float, hi: float, comments=()) -> str:
    """The bound itself: for every s in the box, lo <= Y_0 <= hi."""
    return "\n".join(_header(comments) + _box(s_lo, s_hi) + [
        "; the claim, to be proved for every input in the box (not a VNN-COMP unsafe set)",
        f"(assert (>= Y_0 {number(lo)}))", f"(assert (<= Y_0 {number(hi)}))", ""])


_ATOM = re.compile(r"\((<=|>=)\s+([XY])_0\s+(-?[0-9]+(?:\.[0-9]*)?)\)")


def read(text: str) -> dict:
    """The parts of a property written by :func:`query` or :func:`claim`:
    ``{"box": (s_lo, s_hi), "kind": "query" | "claim", "lo": float, "hi": float}``.

    Only this module's own shape is read (one input, one output, the two forms above);
    anything else is a :class:`VnnlibError`, not a guess.
    """
    box = {">=": None, "<=": None}
    out = {}
    kind = None
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.split(";", 1)[0].strip()
        if not line or line.startswith("(declare-const"):
            continue
        atoms = _ATOM.findall(line)
        if not line.startswith("(assert") or not atoms:
            raise VnnlibError(f"line {i}: not a property this reader knows: {line[:60]!r}")
        if line.startswith("(assert (or"):
            if len(atoms) != 2 or {a[0] for a in atoms} != {"<=", ">="} or {a[1] for a in atoms} != {"Y"}:
                raise VnnlibError(f"line {i}: the disjunction must be Y_0 <= lo or Y_0 >= hi")
            kind = "query"
            for op, _, v in atoms:
                out["lo" if op == "<=" else "hi"] = float(v)
            continue
        if len(atoms) != 1:
            raise VnnlibError(f"line {i}: one comparison per assertion")
        op, var, v = atoms[0]
        if var == "X":
            box[op] = float(v)
        else:
            kind = kind or "claim"
            out["lo" if op == ">=" else "hi"] = float(v)
    if box[">="] is None or box["<="] is None:
        raise VnnlibError("no input box (X_0 >= a and X_0 <= b)")
    if kind is None or set(out) != {"lo", "hi"}:
        raise VnnlibError("no output condition on Y_0 (both ends)")
    return {"box": (box[">="], box["<="]), "kind": kind, "lo": out["lo"], "hi": out["hi"]}


def counterexample(xs, ys) -> str:
    """A counterexample as VNN-COMP tools write it: ``sat``, then every input and output
    as ``((X_0 v) (X_1 v) ... (Y_0 v))``, one pair a line."""
    pairs = [f"(X_{i} {number(v)})" for i, v in enumerate(np.asarray(xs, dtype=np.float64).reshape(-1))]
    pairs += [f"(Y_{i} {number(v)})" for i, v in enumerate(np.asarray(ys, dtype=np.float64).reshape(-1))]
    return "sat\n(" + "\n ".join(pairs) + ")\n"


_PAIR = re.compile(r"\(([XY])_([0-9]+)\s+(-?[0-9]+(?:\.[0-9]*)?(?:[eE][-+]?[0-9]+)?)\)")


def read_counterexample(text: str) -> tuple:
    """(status, X values, Y values) of a counterexample file (``sat`` and the pairs)."""
    lines = text.strip().splitlines()
    if not lines or lines[0].strip() not in ("sat", "unsat", "unknown", "timeout"):
        raise VnnlibError("a counterexample file starts with its status (sat)")
    got = {"X": {}, "Y": {}}
    for var, i, v in _PAIR.findall(" ".join(lines[1:])):
        got[var][int(i)] = float(v)
    xs = [got["X"][i] for i in range(len(got["X"]))] if set(got["X"]) == set(range(len(got["X"]))) else None
    ys = [got["Y"][i] for i in range(len(got["Y"]))] if set(got["Y"]) == set(range(len(got["Y"]))) else None
    if xs is None or ys is None:
        raise VnnlibError("the counterexample's X_i and Y_i are not numbered 0, 1, ...")
    return lines[0].strip(), xs, ys


__all__ = ["VnnlibError", "claim", "counterexample", "number", "query", "read", "read_counterexample"]
