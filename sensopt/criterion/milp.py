"""A profile class over piecewise-linear bounds as a MILP, for the back ends in ``solvers/``.

Per pose p with pieces j (on [a_j, b_j]: g <= min(slope_j s + icpt_j, cap_j)): a binary z_j
picks the piece, w_j = s_p z_j (the convex-hull form of the disjunction), and t_p is the
bound's value:

    sum_j z_j = 1,  s_p = sum_j w_j,  a_j z_j <= w_j <= b_j z_j,
    t_p <= sum_j (slope_j w_j + icpt_j z_j),  t_p <= sum_j cap_j z_j;   maximise sum_p t_p.

The class adds constraints on s: equal strengths (square), |s_{p+1} - s_p| <= r (rate),
s_{p+1} >= s_p (onset) or <= (clearing), and for at most K segments binaries y_p >=
|s_{p+1} - s_p| with sum_p y_p <= K - 1. With z relaxed to [0, 1] it is the LP relaxation:
still an upper bound, looser.
"""
from __future__ import annotations

import numpy as np

from ..solvers import Problem


def class_problem(g, cls):
    """The MILP of maximising sum_p g_p(s_p) over ``cls`` (not windowed, not monotone:
    monotone is solved as onset and clearing)."""
    P, N = g.P, g.pose.size
    # variable layout: z (N), w (N), s (P), t (P), y (P - 1, segments only)
    iz, iw, is_, it = 0, N, 2 * N, 2 * N + P
    n = 2 * N + 2 * P
    seg = cls.kind == "segments"
    iy = n
    if seg:
        n += max(P - 1, 0)
    ub_rows, ub_cols, ub_vals, b_ub = [], [], [], []
    eq_rows, eq_cols, eq_vals, b_eq = [], [], [], []
    m_ub = [0]
    m_eq = [0]

    def add(rows, cols, vals, rhs, kind):
        """Append constraints; rows are local indices 0..k-1 of the block added."""
        rows = np.asarray(rows, dtype=np.int64)
        target = (ub_rows, ub_cols, ub_vals, b_ub, m_ub) if kind == "ub" else (
            eq_rows, eq_cols, eq_vals, b_eq, m_eq)
        target[0].append(rows + target[4][0])
        target[1].append(np.asarray(cols, dtype=np.int64))
        target[2].append(np.asarray(vals, dtype=np.float64))
        rhs = np.asarray(rhs, dtype=np.float64)
        target[3].append(rhs)
        target[4][0] += rhs.size

    j = np.arange(N)
    pose = g.pose
    ones_N = np.ones(N)
    # sum_j z_j = 1 per pose
    add(pose, iz + j, ones_N, np.ones(P), "eq")
    # s_p - sum_j w_j = 0
    add(np.concatenate([np.arange(P), pose]), np.concatenate([is_ + np.arange(P), iw + j]),
        np.concatenate([np.ones(P), -ones_N]), np.zeros(P), "eq")
    # a_j z_j - w_j <= 0 ; w_j - b_j z_j <= 0
    add(np.concatenate([j, j]), np.concatenate([iz + j, iw + j]), np.concatenate([g.a, -ones_N]),
        np.zeros(N), "ub")
    add(np.concatenate([j, j]), np.concatenate([iw + j, iz + j]), np.concatenate([ones_N, -g.b]),
        np.zeros(N), "ub")
    # t_p - sum_j (slope_j w_j + icpt_j z_j) <= 0 ; t_p - sum_j cap_j z_j <= 0
    add(np.concatenate([np.arange(P), pose, pose]),
        np.concatenate([it + np.arange(P), iw + j, iz + j]),
        np.concatenate([np.ones(P), -g.slope, -g.icpt]), np.zeros(P), "ub")
    add(np.concatenate([np.arange(P), pose]), np.concatenate([it + np.arange(P), iz + j]),
        np.concatenate([np.ones(P), -g.cap]), np.zeros(P), "ub")
    # the class, on consecutive strengths d_p = s_{p+1} - s_p
    k = np.arange(P - 1)
    nxt, cur = is_ + k + 1, is_ + k
    diff_rows = np.concatenate([k, k])
    # plus: s_{p+1} - s_p ; minus: s_p - s_{p+1}
    plus = (np.concatenate([nxt, cur]), np.concatenate([np.ones(P - 1), -np.ones(P - 1)]))
    minus = (np.concatenate([nxt, cur]), np.concatenate([-np.ones(P - 1), np.ones(P - 1)]))
    if P > 1:
        if cls.kind == "single":
            add(diff_rows, *plus, np.zeros(P - 1), "eq")
        elif cls.kind == "rate":
            r = float(cls.param)
            add(diff_rows, *plus, np.full(P - 1, r), "ub")
            add(diff_rows, *minus, np.full(P - 1, r), "ub")
        elif cls.kind == "onset":
            add(diff_rows, *minus, np.zeros(P - 1), "ub")
        elif cls.kind == "clearing":
            add(diff_rows, *plus, np.zeros(P - 1), "ub")
        elif seg:
            rows3 = np.concatenate([k, k, k])
            add(rows3, np.concatenate([nxt, cur, iy + k]),
                np.concatenate([np.ones(P - 1), -np.ones(P - 1), -np.ones(P - 1)]),
                np.zeros(P - 1), "ub")
            add(rows3, np.concatenate([nxt, cur, iy + k]),
                np.concatenate([-np.ones(P - 1), np.ones(P - 1), -np.ones(P - 1)]),
                np.zeros(P - 1), "ub")
            add(np.zeros(P - 1, dtype=np.int64), iy + k, np.ones(P - 1), [cls.param - 1], "ub")
        elif cls.kind != "free":
            raise ValueError(f"no MILP for profile class {cls.name!r}")
    c = np.zeros(n)
    c[it:it + P] = 1.0
    lb = np.zeros(n)
    ub = np.ones(n)
    lb[it:it + P] = -np.inf
    ub[it:it + P] = np.inf
    integrality = np.zeros(n, dtype=bool)
    integrality[iz:iz + N] = True
    if seg:
        integrality[iy:] = True

    def coo(rows, cols, vals):
        if not rows:
            return None
        return (np.concatenate(rows), np.concatenate(cols), np.concatenate(vals))

    return Problem(
        c=c, A_ub=coo(ub_rows, ub_cols, ub_vals),
        b_ub=np.concatenate(b_ub) if b_ub else None,
        A_eq=coo(eq_rows, eq_cols, eq_vals), b_eq=np.concatenate(b_eq) if b_eq else None,
        lb=lb, ub=ub, integrality=integrality, sense="max",
        names={"z": slice(iz, iz + N), "w": slice(iw, iw + N), "s": slice(is_, is_ + P),
               "t": slice(it, it + P)},
    )


def read_profile(problem, x) -> np.ndarray:
    return np.clip(np.asarray(x)[problem.names["s"]], 0.0, 1.0)
