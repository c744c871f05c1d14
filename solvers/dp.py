"""Exact dynamic programmes for chain-structured profile classes.

The problem: maximise sum_p g_p(s_p) over profiles s in [0, 1]^P of a class, where every
g_p is piecewise linear, given as pieces that tile [0, 1]: on [a, b] it is
min(slope * s + icpt, cap). At a shared edge the larger of the two pieces' values is taken
(the closure), which is what an upper bound sound on each closed piece allows.

Why a finite candidate set is exact. Fix, for every pose, the cell of its function's
breakpoints (piece edges and the kink where the line meets the cap) that s_p lies in; on
that product of cells the objective is linear and the class is a polytope, so the maximum
is at a vertex. At a vertex every maximal run of poses joined by tight class constraints
contains a pose at a cell end g of the union G of all breakpoints, so:

* one strength, at most K segments, monotone: every s_p lies in G;
* rate limit r (|s_{p+1} - s_p| <= r): every s_p lies in {g + k r} with g in G, k integer.

At a point where a pose's pieces meet, either piece may be taken (the larger value), as
the MILP's piece choice allows. The programme runs over those candidates, which makes it
exact up to float64 rounding;
transitions use |c - c'| <= r (1 + 1e-12), a relaxation of the class by that rounding, so
the value can only err upwards. :data:`PAD` is added to every value returned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PAD = 1e-12  # absolute upward pad on every returned value, for float64 rounding
KINDS = ("free", "single", "rate", "segments", "onset", "clearing")


class TooLarge(RuntimeError):
    """The candidate set exceeds the programme's budget; use a MILP back end instead."""


@dataclass(frozen=True)
class PiecewiseUpper:
    """Ragged pieces of P functions, flat, sorted by (pose, a), tiling [0, 1] per pose."""

    P: int
    pose: np.ndarray  # (N,) int
    a: np.ndarray
    b: np.ndarray
    slope: np.ndarray
    icpt: np.ndarray
    cap: np.ndarray

    def __post_init__(self):
        n = self.pose.shape[0]
        for k in ("a", "b", "slope", "icpt", "cap"):
            v = getattr(self, k)
            if v.shape != (n,):
                raise ValueError(f"piece array {k} has shape {v.shape}, expected ({n},)")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"piece array {k} has NaN or infinite entries")
        starts = self.starts
        if len(starts) != self.P + 1 or np.any(np.diff(starts) < 1):
            raise ValueError("every pose needs at least one piece, poses sorted")
        first, last = starts[:-1], starts[1:] - 1
        inner = np.ones(n, dtype=bool)
        inner[last] = False
        if (np.any(self.a[first] != 0.0) or np.any(self.b[last] != 1.0)
                or np.any(self.b[inner] != self.a[np.nonzero(inner)[0] + 1])
                or np.any(self.b <= self.a)):
            raise ValueError("each pose's pieces must tile [0, 1]: 0 = a_0 < b_0 = a_1 < ... = 1")

    @property
    def starts(self) -> np.ndarray:
        return np.searchsorted(self.pose, np.arange(self.P + 1))

    def subset(self, poses) -> "PiecewiseUpper":
        poses = np.asarray(poses, dtype=np.int64)
        st = self.starts
        idx = np.concatenate([np.arange(st[p], st[p + 1]) for p in poses])
        new_pose = np.repeat(np.arange(len(poses)), st[poses + 1] - st[poses])
        # whole poses of a checked tiling are a tiling: not checked again (the windowed
        # criterion takes one subset per window, and the checks were most of its time)
        out = object.__new__(PiecewiseUpper)
        for k, v in (("P", len(poses)), ("pose", new_pose), ("a", self.a[idx]), ("b", self.b[idx]),
                     ("slope", self.slope[idx]), ("icpt", self.icpt[idx]), ("cap", self.cap[idx])):
            object.__setattr__(out, k, v)
        return out

    def breakpoints(self) -> np.ndarray:
        """The union G of every pose's piece edges and kinks, sorted, 0 and 1 included."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            kink = (self.cap - self.icpt) / self.slope
        inside = (self.slope != 0) & (kink > self.a) & (kink < self.b)
        return np.unique(np.concatenate([[0.0, 1.0], self.a, self.b, kink[inside]]))

    def evaluate(self, s: np.ndarray, side: str = "max") -> np.ndarray:
        """g_p at every strength of the sorted vector s, for every pose: (P, len(s)).

        At a piece edge, ``side`` picks the piece on the ``left`` (its end), on the
        ``right`` (its start), or the larger of the two (``max``, the closure).
        """
        s = np.asarray(s, dtype=np.float64)
        out = np.empty((self.P, s.size))
        st = self.starts
        for p in range(self.P):
            lo, hi = st[p], st[p + 1]
            if side == "right":
                j = np.maximum(np.searchsorted(self.a[lo:hi], s, side="right") - 1, 0) + lo
            else:
                j = np.minimum(np.searchsorted(self.b[lo:hi], s, side="left"), hi - lo - 1) + lo
            v = np.minimum(self.slope[j] * s + self.icpt[j], self.cap[j])
            if side == "max":
                edge = (s == self.b[j]) & (j + 1 < hi)
                if edge.any():
                    k = j[edge] + 1
                    v2 = np.minimum(self.slope[k] * s[edge] + self.icpt[k], self.cap[k])
                    v[edge] = np.maximum(v[edge], v2)
            out[p] = v
        return out

    def value_at(self, profile: np.ndarray) -> np.ndarray:
        """g_p(profile[p]) for every pose: (P,), the larger side at an edge (the closure)."""
        s = np.asarray(profile, dtype=np.float64)
        j = self.piece_index(s)
        return np.minimum(self.slope[j] * s + self.icpt[j], self.cap[j])

    def piece_index(self, profile: np.ndarray) -> np.ndarray:
        """For every pose, the piece that gives g_p(profile[p]) (the larger side at an edge)."""
        st = self.starts
        out = np.empty(self.P, dtype=np.int64)
        for p in range(self.P):
            lo, hi = st[p], st[p + 1]
            s = float(profile[p])
            j = min(int(np.searchsorted(self.b[lo:hi], s, side="left")), hi - lo - 1) + lo
            if s == self.b[j] and j + 1 < hi:
                v1 = min(self.slope[j] * s + self.icpt[j], self.cap[j])
                v2 = min(self.slope[j + 1] * s + self.icpt[j + 1], self.cap[j + 1])
                j = j + 1 if v2 > v1 else j
            out[p] = j
        return out


@dataclass(frozen=True)
class DPResult:
    value: float  # max of the sum over poses (PAD included)
    profile: np.ndarray  # (P,) a maximiser, in the class up to the 1e-12 relaxation
    candidates: int  # size of the candidate set


def _sparse_table(v: np.ndarray) -> list:
    table = [v]
    k = 1
    while 2 * k <= v.size:
        prev = table[-1]
        table.append(np.maximum(prev[:-k], prev[k:]))
        k *= 2
    return table


def _range_max(table: list, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max v[lo[i]:hi[i] + 1] for every i (lo <= hi)."""
    length = hi - lo + 1
    k = np.floor(np.log2(length)).astype(np.int64)
    out = np.empty(lo.size)
    for level in np.unique(k):
        m = k == level
        t = table[level]
        out[m] = np.maximum(t[lo[m]], t[hi[m] - (1 << level) + 1])
    return out


def _rate_candidates(G: np.ndarray, r: float, limit: int) -> np.ndarray:
    steps = int(np.ceil(1.0 / r)) + 1
    if G.size * (2 * steps + 1) > 4 * limit:
        raise TooLarge(f"rate {r:g}: about {G.size * steps} candidates (limit {limit})")
    k = np.arange(-steps, steps + 1)
    C = (G[:, None] + k[None, :] * r).reshape(-1)
    C = np.unique(C[(C >= 0.0) & (C <= 1.0)])
    if C.size > limit:
        raise TooLarge(f"rate {r:g}: {C.size} candidates (limit {limit})")
    return C


def maximise(g: PiecewiseUpper, kind: str, param: float | int | None = None,
             limit: int = 400_000, grid=None, values=None) -> DPResult:
    """Exact max of sum_p g_p(s_p) over the class ``kind`` (see :data:`KINDS`).

    ``param`` is r for ``rate`` and K for ``segments``. ``limit`` caps the candidate set;
    beyond it :class:`TooLarge` is raised. ``grid`` and ``values`` (g evaluated there, (P,
    len(grid))), if given, are a sorted superset of g's breakpoints, taken as the candidates
    of every kind but ``rate``: the maximum over more feasible strengths is the same (a
    window's poses share the route's grid, evaluated once).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown class {kind!r}; choose one of {', '.join(KINDS)}")
    if kind == "rate" and (param is None or not param >= 0):
        raise ValueError(f"a rate limit needs r >= 0, got {param!r}")
    P = g.P
    if kind == "rate" or grid is None:
        G, values = g.breakpoints(), None
    else:
        G = np.asarray(grid, dtype=np.float64)

    def at(C):
        return g.evaluate(C) if values is None else values
    # K >= P constant runs bound nothing on P poses: the free class (its table would be
    # (P, K, candidates), so a K of 1e8 is never allocated)
    if kind == "free" or (kind == "rate" and param >= 1.0) or (
            kind == "segments" and param is not None and param >= P and int(param) == param):
        V = at(G)
        j = V.argmax(axis=1)
        return DPResult(float(V[np.arange(P), j].sum()) + PAD, G[j], G.size)
    if kind == "single" or (kind == "rate" and param == 0) or (kind == "segments" and param == 1):
        C = G
        V = at(C)
        tot = V.sum(axis=0)
        j = int(tot.argmax())
        return DPResult(float(tot[j]) + PAD, np.full(P, C[j]), C.size)
    if kind == "rate":
        r = float(param)
        C = _rate_candidates(G, r, limit)
        V = g.evaluate(C)
        h = r * (1 + 1e-12)
        lo = np.searchsorted(C, C - h, side="left")
        hi = np.searchsorted(C, C + h, side="right") - 1
        acc = [V[0]]
        for p in range(1, P):
            acc.append(V[p] + _range_max(_sparse_table(acc[-1]), lo, hi))
        prof = np.empty(P)
        i = int(acc[-1].argmax())
        prof[-1] = C[i]
        for p in range(P - 2, -1, -1):
            w = acc[p][lo[i]:hi[i] + 1]
            i = lo[i] + int(w.argmax())
            prof[p] = C[i]
        return DPResult(float(acc[-1].max()) + PAD, prof, C.size)
    if kind in ("onset", "clearing"):
        C = G
        V = at(C)
        if kind == "clearing":  # non-increasing along the route = non-decreasing in reverse
            V = V[:, ::-1]
            C = C[::-1]
        acc = [V[0]]
        for p in range(1, P):
            acc.append(V[p] + np.maximum.accumulate(acc[-1]))
        prof = np.empty(P)
        i = int(acc[-1].argmax())
        prof[-1] = C[i]
        for p in range(P - 2, -1, -1):
            i = int(acc[p][: i + 1].argmax())
            prof[p] = C[i]
        return DPResult(float(acc[-1].max()) + PAD, prof, C.size)
    # segments: at most K constant runs
    K = int(param)
    if K < 1 or K != param:
        raise ValueError(f"segments needs a whole number K >= 1, got {param!r}")
    C = G
    V = at(C)
    acc = np.empty((P, K, C.size))
    acc[0] = V[0]
    for p in range(1, P):
        prev = acc[p - 1]
        best_prev = prev.max(axis=1)  # (K,)
        acc[p, 0] = V[p] + prev[0]
        if K > 1:
            acc[p, 1:] = V[p] + np.maximum(prev[1:], best_prev[:-1, None])
    prof = np.empty(P)
    k = K - 1
    i = int(acc[-1, k].argmax())
    value = float(acc[-1, k, i])
    prof[-1] = C[i]
    for p in range(P - 1, 0, -1):
        # acc[p, k, i] = V[p, i] + max(acc[p-1, k, i], max acc[p-1, k-1]) ; follow the larger
        stay = acc[p - 1, k, i]
        if k > 0 and acc[p - 1, k - 1].max() > stay:
            k -= 1
            i = int(acc[p - 1, k].argmax())
        prof[p - 1] = C[i]
    return DPResult(value + PAD, prof, C.size)
