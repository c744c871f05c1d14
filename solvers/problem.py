"""The records every back end shares: a problem as arrays, a solution, the status vocabulary.

A :class:`Problem` is plain numpy: the objective vector, constraint matrices as COO
triplets ``(rows, cols, vals)`` whose row count is the length of the matching right-hand
side, bounds and an integrality mask. No scipy, no modelling layer; a back end turns it
into whatever its solver wants (see ``solvers.highs`` and ``solvers.clarabel``).

Conventions, all checked by :meth:`Problem.validate`:

* ``lb`` defaults to ``-inf`` and ``ub`` to ``+inf``: a variable is **free** unless a
  bound says otherwise (not ``x >= 0`` as in many LP texts). Bounds may be infinite;
  ``lb = +inf`` or ``ub = -inf`` is rejected.
* Repeated ``(row, col)`` pairs in a triplet are **summed** (the usual COO meaning);
  explicit zeros are allowed and ignored.
* ``c``, the matrix values and the right-hand sides must be finite.
* ``sense`` is ``"max"`` or ``"min"``; ``offset`` is added to the objective and to the
  dual bound of the solution.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np
from ..core.errors import SensoptError

__all__ = ["STATUSES", "SolverError", "Problem", "Solution", "coo"]

#: What a solve can end in. "optimal" for a MILP means optimal within the gaps asked for
#: (HiGHS's defaults are a relative gap of 1e-4 and an absolute gap of 1e-6); the dual
#: bound of the solution is valid either way.
STATUSES = ("optimal", "infeasible", "unbounded", "time_limit", "iteration_limit", "error")


class SolverError(SensoptError, RuntimeError):
    """A back end is missing, unknown, or cannot take this problem."""


def coo(matrix) -> tuple:
    """The COO triplet ``(rows, cols, vals)`` of the nonzeros of a dense 2-D array.

    A convenience for small problems written out by hand; the row count is the length of
    the right-hand side that goes with it.
    """
    a = np.asarray(matrix, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"coo: expected a 2-D array, got shape {a.shape}")
    rows, cols = np.nonzero(a)
    return rows.astype(np.int64), cols.astype(np.int64), a[rows, cols]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def _vector(value, name: str, n: Optional[int], *, finite: bool) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: not an array of numbers ({e})") from None
    if v.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {v.shape}")
    if n is not None and v.shape[0] != n:
        raise ValueError(f"{name}: expected length {n}, got {v.shape[0]}")
    if np.isnan(v).any():
        raise ValueError(f"{name}: contains NaN at index {int(np.flatnonzero(np.isnan(v))[0])}")
    if finite and not np.isfinite(v).all():
        raise ValueError(f"{name}: contains inf at index {int(np.flatnonzero(~np.isfinite(v))[0])}")
    return v


def _index(value, name: str, size: int, what: str) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name}: expected integer indices, got dtype {a.dtype}")
    a = a.astype(np.int64)
    bad = (a < 0) | (a >= size)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}: index {int(a[k])} at position {k} is outside 0..{size - 1} "
                         f"({size} {what})")
    return a


def _matrix(triplet, b, name: str, bname: str, n: int):
    """Check one (A, b) pair; returns the normalised triplet and right-hand side."""
    if triplet is None and b is None:
        empty_i = np.zeros(0, dtype=np.int64)
        return (empty_i, empty_i, np.zeros(0)), np.zeros(0)
    if triplet is None or b is None:
        given, missing = (name, bname) if b is None else (bname, name)
        raise ValueError(f"{given} is given but {missing} is not: pass both or neither")
    if not isinstance(triplet, (tuple, list)) or len(triplet) != 3:
        raise ValueError(f"{name}: expected a COO triplet (rows, cols, vals)")
    b = _vector(b, bname, None, finite=True)
    m = b.shape[0]
    rows = _index(triplet[0], f"{name} rows", m, f"rows, the length of {bname}")
    cols = _index(triplet[1], f"{name} cols", n, "variables, the length of c")
    vals = _vector(triplet[2], f"{name} vals", None, finite=True)
    if not rows.shape[0] == cols.shape[0] == vals.shape[0]:
        raise ValueError(f"{name}: rows, cols and vals have different lengths "
                         f"({rows.shape[0]}, {cols.shape[0]}, {vals.shape[0]})")
    return (rows, cols, vals), b


@dataclass(frozen=True, eq=False)
class Problem:
    """Optimise ``c @ x + offset`` subject to ``A_ub x <= b_ub``, ``A_eq x == b_eq``,
    ``lb <= x <= ub``, ``x[j]`` integer where ``integrality[j]``.

    Matrices are COO triplets ``(rows, cols, vals)`` (int, int, float arrays); the row
    count of ``A_ub`` is ``len(b_ub)`` and that of ``A_eq`` is ``len(b_eq)``. Unset bounds
    are infinite: ``lb`` defaults to ``-inf`` (free variables), ``ub`` to ``+inf``.
    ``names`` optionally maps a variable-block name to a slice of ``x``
    (see :meth:`blocks`).

    Equality compares identity (the fields are arrays). Call :meth:`validate` (``solve``
    does) for a checked copy with every field filled in and read-only arrays.
    """

    c: np.ndarray
    A_ub: Optional[tuple] = None
    b_ub: Optional[np.ndarray] = None
    A_eq: Optional[tuple] = None
    b_eq: Optional[np.ndarray] = None
    lb: Optional[np.ndarray] = None
    ub: Optional[np.ndarray] = None
    integrality: Optional[np.ndarray] = None
    sense: str = "max"
    offset: float = 0.0
    names: Optional[dict] = None

    def validate(self) -> "Problem":
        """A checked, normalised copy; ``ValueError`` naming the first thing wrong.

        Checks shapes, finiteness of ``c``, of the matrix values and of the right-hand
        sides (bounds may be infinite but not NaN), ``lb <= ub``, index ranges, the
        integrality mask, ``sense`` and ``offset``. The copy has float64 ``c``/``b``/bounds,
        int64 indices, a bool ``integrality``, explicit infinite bounds and empty (not
        ``None``) constraint blocks, all read-only.
        """
        c = _vector(self.c, "c", None, finite=True)
        n = c.shape[0]
        if n == 0:
            raise ValueError("c: the problem has no variables")
        A_ub, b_ub = _matrix(self.A_ub, self.b_ub, "A_ub", "b_ub", n)
        A_eq, b_eq = _matrix(self.A_eq, self.b_eq, "A_eq", "b_eq", n)
        lb = np.full(n, -np.inf) if self.lb is None else _vector(self.lb, "lb", n, finite=False)
        ub = np.full(n, np.inf) if self.ub is None else _vector(self.ub, "ub", n, finite=False)
        if np.isposinf(lb).any():
            raise ValueError(f"lb: +inf at index {int(np.flatnonzero(np.isposinf(lb))[0])}")
        if np.isneginf(ub).any():
            raise ValueError(f"ub: -inf at index {int(np.flatnonzero(np.isneginf(ub))[0])}")
        crossed = lb > ub
        if crossed.any():
            j = int(np.flatnonzero(crossed)[0])
            raise ValueError(f"lb > ub at index {j} ({lb[j]!r} > {ub[j]!r}); "
                             f"{int(crossed.sum())} such variable(s)")
        if self.integrality is None:
            integ = np.zeros(n, dtype=bool)
        else:
            raw = np.asarray(self.integrality)
            if raw.ndim != 1 or raw.shape[0] != n:
                raise ValueError(f"integrality: expected shape ({n},), got {raw.shape}")
            if raw.dtype != bool:
                if not np.isin(raw, (0, 1)).all():
                    raise ValueError("integrality: expected a bool mask (or 0/1 values)")
            integ = raw.astype(bool)
        if self.sense not in ("max", "min"):
            raise ValueError(f"sense: expected 'max' or 'min', got {self.sense!r}")
        try:
            offset = float(self.offset)
        except (TypeError, ValueError):
            raise ValueError(f"offset: not a number ({self.offset!r})") from None
        if not math.isfinite(offset):
            raise ValueError(f"offset: must be finite, got {offset!r}")
        names = None
        if self.names is not None:
            names = dict(self.names)
            for key, s in names.items():
                if not isinstance(s, slice):
                    raise ValueError(f"names[{key!r}]: expected a slice, got {type(s).__name__}")
                if (s.start is not None and not -n <= s.start <= n) or \
                        (s.stop is not None and not -n <= s.stop <= n):
                    raise ValueError(f"names[{key!r}]: {s} reaches outside 0..{n}")
        f = _frozen
        return replace(
            self, c=f(c), A_ub=tuple(f(a) for a in A_ub), b_ub=f(b_ub),
            A_eq=tuple(f(a) for a in A_eq), b_eq=f(b_eq), lb=f(lb), ub=f(ub),
            integrality=f(integ), offset=offset, names=names)

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(np.shape(self.c)[0])

    @property
    def m_ub(self) -> int:
        """Number of ``<=`` rows."""
        return 0 if self.b_ub is None else int(np.shape(self.b_ub)[0])

    @property
    def m_eq(self) -> int:
        """Number of ``==`` rows."""
        return 0 if self.b_eq is None else int(np.shape(self.b_eq)[0])

    @property
    def is_mip(self) -> bool:
        """True when some variable must be integer."""
        return self.integrality is not None and bool(np.any(self.integrality))

    def blocks(self, x) -> dict:
        """``{name: x[slice]}`` for the blocks in ``names`` (empty when there are none)."""
        x = np.asarray(x)
        return {key: x[s] for key, s in (self.names or {}).items()}


@dataclass(frozen=True, eq=False)
class Solution:
    """What a back end returns.

    ``objective`` is the value of the returned ``x`` (the incumbent), offset included.
    ``bound`` is the **dual** bound, offset included: for ``"max"`` an upper bound on the
    true optimum, for ``"min"`` a lower bound. For an LP at optimality it equals
    ``objective``; for a MILP it is HiGHS's ``mip_dual_bound`` and stays valid on a time
    limit. It is ``-inf`` (max) / ``+inf`` (min) when the problem was found infeasible,
    ``+inf`` (max) / ``-inf`` (min) when unbounded, and ``None`` when nothing is known.
    A certificate must read ``bound`` (padded by ``info["tolerance"]``), never
    ``objective``.
    """

    status: str
    objective: Optional[float]
    bound: Optional[float]
    x: Optional[np.ndarray]
    solver: str
    seconds: float
    relaxed: bool = False
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status: {self.status!r} is not one of {STATUSES}")

    @property
    def ok(self) -> bool:
        """True when the solve ended optimal."""
        return self.status == "optimal"


def status_bound(status: str, sense: str) -> Optional[float]:
    """The dual bound a status alone implies: the max of an infeasible problem is -inf
    (the min +inf), that of an unbounded one +inf (the min -inf); otherwise unknown."""
    sign = 1.0 if sense == "max" else -1.0
    if status == "infeasible":
        return -sign * math.inf
    if status == "unbounded":
        return sign * math.inf
    return None


def objective_of(problem: Problem, x: np.ndarray) -> float:
    """``c @ x + offset``: the objective of a returned point, computed here for every back end."""
    return float(np.dot(problem.c, x) + problem.offset)
