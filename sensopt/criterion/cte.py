"""The worst cross-track error over a profile class, through a linear closed-loop model.

The model (:class:`sensopt.closedloop.errormodel.ErrorModel`) says the CTE at tick k is

    CTE_k = cte0_k + sum_j H[k, j] D_j(s_j) (+ a model-error term, |.| <= env_k),

with ``D_j`` the deviation of the command at tick j (bounded on pieces of s by a
:class:`~sensopt.bounds.PieceSet` over the per-tick family) and ``env`` the model-error allowance per
tick (the caller's rule: a validated constant, or ``|H| @ residual``, the fitted feedback's
residual at every tick). The certified upper side is max_k of cte0_k + env_k plus the
largest ``sum_j H[k, j] D_j(s_j)`` over the class, which is a road-weighted version of the
lap-mean criterion: the weights are the impulse response's row ``H[k]``, of either sign.
A weight ``h < 0`` turns an upper bound on ``-D`` into one on ``h D`` (``|h| * upper(-1)``).

Per class:

* ``triangle`` (any strength per tick): the sum splits per tick, so the maximum is
  ``H+ @ max_s upper(+1) + H- @ max_s upper(-1)``, exact for the bounds, for every k at once;
* ``square`` (one strength): per piece of a shared grid, the smaller of the summed linear
  bounds at the piece's better end, the summed caps and the per-tick maxima on the piece;
* ``circle`` (s = 1): the forward values at s = 1, plus |H| times the margin;
* ``rate:R``, ``segments:K``, ``monotone``: per tick k, the exact dynamic programme of
  ``solvers.dp`` on the ticks before k within the response's horizon, the rest of the
  route taken as free (a sound remainder). Ticks are solved in decreasing order of their
  triangle bound, which bounds every class, until no unsolved tick can beat the best.

A class's rate R is per captured pose step, so per tick it is R / ``ticks_per_pose``.
Every value is for one direction's lap; the caller takes the worse direction. The exhibited
side is a real profile's modelled CTE: a member of the class whose deviations are the
network's own (evaluated, not bounded), driven through the same model without the allowance.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..solvers import dp
from .profile import ProfileClass

TAIL_M = 1e-3  # the horizon of a tick's programme: the ticks before it whose weight is left
MAX_SOLVES = 60  # programmes per class and side before the rest is taken from the triangle


@dataclass(frozen=True)
class CteSide:
    """One side (``hi``: the car pushed left, the largest CTE; ``lo``: the smallest)."""

    certified: float  # bound on max_k CTE_k (hi) or min_k CTE_k (lo), m
    tick: int  # where the bound is largest
    exhibited: float  # a member's modelled CTE at its worst tick, m
    exhibited_tick: int
    witness: np.ndarray  # (K,) the member's strength per tick
    solves: int = 0
    model_only: float = float("nan")  # the certified bound without the model-error allowance


@dataclass(frozen=True)
class CteOutcome:
    """Certified and exhibited extremes of the CTE over one class on one lap."""

    profile_class: str
    hi: CteSide
    lo: CteSide
    seconds: float
    info: dict = field(default_factory=dict)

    def worst(self, which: str = "certified") -> float:
        """``certified``, ``exhibited`` or ``model`` (certified without the allowance)."""
        if which == "certified":
            return max(self.hi.certified, -self.lo.certified)
        if which == "model":
            return max(self.hi.model_only, -self.lo.model_only)
        return max(self.hi.exhibited, -self.lo.exhibited)

    def worse_side(self, which: str = "certified") -> str:
        if which == "certified":
            return "hi" if self.hi.certified >= -self.lo.certified else "lo"
        return "hi" if self.hi.exhibited >= -self.lo.exhibited else "lo"


def piece_max(g) -> np.ndarray:
    """max over [0, 1] of every pose's piecewise-linear upper bound ``g`` (P,)."""
    va = g.slope * g.a + g.icpt
    vb = g.slope * g.b + g.icpt
    per = np.minimum(g.cap, np.maximum(va, vb))
    out = np.full(g.P, -np.inf)
    np.maximum.at(out, g.pose, per)
    return out


def _weighted(gp, gm, h: np.ndarray, poses: np.ndarray):
    """The PiecewiseUpper of h_j D_j over ``poses`` (upper(+1) scaled where h >= 0,
    upper(-1) scaled by |h| where h < 0)."""
    sub_p, sub_m = gp.subset(poses), gm.subset(poses)
    w = h[poses][sub_p.pose]
    neg = w < 0
    aw = np.abs(w)
    pick = lambda a, b: np.where(neg, b, a) * aw  # noqa: E731
    return replace(sub_p, slope=pick(sub_p.slope, sub_m.slope), icpt=pick(sub_p.icpt, sub_m.icpt),
                   cap=pick(sub_p.cap, sub_m.cap))


class CteProblem:
    """The worst CTE of one lap's model over profile classes.

    ``H`` (K + 1, K), ``cte0`` (K + 1,), ``env`` (K + 1,) the model-error allowance,
    ``pieces`` a PieceSet over the K ticks' family, ``samples`` (grid (M,), D values (K, M))
    of the real network's deviations on a grid of strengths (for the exhibited side), and
    ``evaluate(profile (K,)) -> D (K,)`` the real deviations at any profile.
    """

    def __init__(self, H, cte0, env, pieces, samples, evaluate, ticks_per_pose: int = 1):
        self.H = np.asarray(H, dtype=np.float64)
        self.cte0 = np.asarray(cte0, dtype=np.float64)
        self.env = np.asarray(env, dtype=np.float64)
        K = self.H.shape[1]
        if self.H.shape != (K + 1, K) or self.cte0.shape != (K + 1,) or self.env.shape != (K + 1,):
            raise ValueError(f"H must be (K + 1, K) with cte0 and env (K + 1,), got {self.H.shape}, "
                             f"{self.cte0.shape}, {self.env.shape}")
        if pieces.P != K:
            raise ValueError(f"the pieces cover {pieces.P} ticks, the model {K}")
        self.K = K
        self.pieces = pieces
        self.grid, self.dgrid = (np.asarray(samples[0], dtype=np.float64),
                                 np.asarray(samples[1], dtype=np.float64))
        self.evaluate = evaluate
        self.ticks_per_pose = int(ticks_per_pose)
        self._reset(pieces)  # gp, gm: upper bounds on D and -D; up, dn: their maxima
        self.Hp, self.Hm = np.maximum(self.H, 0.0), np.maximum(-self.H, 0.0)

    # -------------------------------------------------------------------------- helpers
    def _H(self, sign):
        return (self.Hp, self.Hm) if sign > 0 else (self.Hm, self.Hp)

    def free_bound(self, sign: float) -> np.ndarray:
        """Per tick, the bound on sign * sum_j H[k, j] D_j over any profile (K + 1,)."""
        a, b = self._H(sign)
        return a @ self.up + b @ self.dn

    def response(self, d) -> np.ndarray:
        return self.cte0 + self.H @ d

    def _side(self, sign, bound, ex_profile, solves=0) -> CteSide:
        """A side from a per-tick bound on sign * (sum H D) and an exhibited profile."""
        total = sign * self.cte0 + bound + self.env  # a bound on sign * CTE_k
        k = int(np.argmax(total))
        d = self.evaluate(ex_profile)
        ex = sign * self.response(d)
        j = int(np.argmax(ex))
        model_only = float(sign * np.max(sign * self.cte0 + bound))
        return CteSide(float(sign * total[k]), k, float(sign * ex[j]), j, np.asarray(ex_profile), solves,
                       model_only)

    def _reset(self, pieces) -> None:
        self.pieces = pieces
        self.gp, self.gm = pieces.upper(1.0), pieces.upper(-1.0)
        self.up, self.dn = piece_max(self.gp), piece_max(self.gm)

    def _argmax_piece(self, g) -> np.ndarray:
        """Per tick, the index of the piece whose bound attains max over [0, 1]."""
        per = np.minimum(g.cap, np.maximum(g.slope * g.a + g.icpt, g.slope * g.b + g.icpt))
        order = np.lexsort((-per, g.pose))
        return order[g.starts[:-1]]

    def refine(self, bounder, budget: float | None = None, rounds: int = 12, per_round: int = 64,
               parts: int = 4, gap: float = 0.005) -> dict:
        """Tighten the triangle's bound where it matters: at the worst tick of each side, the
        ticks whose pieces leave the most slack (weight times the bound's excess over the
        sampled extreme) have the piece that attains their maximum cut into ``parts`` and
        bounded again (a child keeps whatever of its parent is tighter, so nothing loosens).
        Stops after ``rounds``, when certified and exhibited are within ``gap`` m, when the
        verdict against ``budget`` is decided (certified within it, or exhibited beyond it), or
        when no piece of the worst ticks has slack left (what remains is the model's envelope,
        which splitting cannot reduce). ``stopped`` in the returned record says which.
        Every class solved afterwards reads the refined pieces (the square needs the uniform
        ones: solve it first)."""
        t0 = time.perf_counter()
        dmax, dmin = self.dgrid.max(axis=1), self.dgrid.min(axis=1)
        done, stopped = 0, "rounds"
        for done in range(rounds + 1):
            picks = []
            worst_c, worst_e = -np.inf, -np.inf
            for sign in (1.0, -1.0):
                a, b = self._H(sign)
                cert = sign * self.cte0 + a @ self.up + b @ self.dn + self.env
                k = int(np.argmax(cert))
                hi_s, lo_s = (dmax, dmin) if sign > 0 else (-dmin, -dmax)
                ex = sign * self.cte0 + a @ hi_s - b @ lo_s
                worst_c, worst_e = max(worst_c, cert[k]), max(worst_e, ex.max())
                picks.append((k, a[k], b[k], hi_s, lo_s))
            if worst_c - worst_e <= gap:
                stopped = "gap"
                break
            if budget is not None and (worst_c <= budget or worst_e > budget):
                stopped = "budget"
                break
            if done == rounds:
                break
            idx = []
            iu, idn = self._argmax_piece(self.gp), self._argmax_piece(self.gm)
            for k, wa, wb, hi_s, lo_s in picks:
                slack_up = wa * (self.up - hi_s)
                slack_dn = wb * (self.dn + lo_s)
                top = np.argsort(-(slack_up + slack_dn))[:per_round]
                idx += [iu[j] for j in top if slack_up[j] > 0] + [idn[j] for j in top if slack_dn[j] > 0]
            if not idx:
                stopped = "no slack"
                break
            self._reset(self.pieces.split(np.unique(idx), bounder, parts))
        return {"rounds": done, "pieces": int(self.pieces.N), "stopped": stopped,
                "seconds": time.perf_counter() - t0}

    # -------------------------------------------------------------------------- classes
    def circle(self) -> CteOutcome:
        t0 = time.perf_counter()
        d = self.pieces.f1 - self.pieces.f0
        pad = np.abs(self.H) @ np.full(self.K, self.pieces.margin)
        sides = []
        for sign in (1.0, -1.0):
            bound = sign * (self.H @ d) + pad
            sides.append(self._side(sign, bound, np.ones(self.K)))
        return CteOutcome("circle", sides[0], sides[1], time.perf_counter() - t0, {"exact": True})

    def triangle(self) -> CteOutcome:
        t0 = time.perf_counter()
        sides = []
        for sign in (1.0, -1.0):
            bound = self.free_bound(sign)
            # the exhibited member: at the best tick, per tick the grid strength whose real
            # deviation pushes that way most
            dd = sign * self.dgrid
            val = sign * self.cte0 + self.Hp @ dd.max(axis=1) - self.Hm @ dd.min(axis=1)
            k = int(np.argmax(val))
            pick = np.where(self.H[k] >= 0, dd.argmax(axis=1), dd.argmin(axis=1))
            sides.append(self._side(sign, bound, self.grid[pick]))
        return CteOutcome("triangle", sides[0], sides[1], time.perf_counter() - t0, {"exact": True})

    def square(self) -> CteOutcome:
        t0 = time.perf_counter()
        ps = self.pieces
        counts = ps.counts()
        n = int(counts[0])
        if not np.all(counts == n):
            raise ValueError("the square class needs the same pieces at every tick")
        a, b = ps.a.reshape(self.K, n), ps.b.reshape(self.K, n)
        if not (np.all(a == a[0]) and np.all(b == b[0])):
            raise ValueError("the square class needs the same pieces at every tick")
        sides = []
        for sign in (1.0, -1.0):
            wp, wm = self._H(sign)  # weights on upper(+1) and on upper(-1)
            best = None
            for g, w in ((self.gp, wp), (self.gm, wm)):
                sl, ic, cp = (x.reshape(self.K, n) for x in (g.slope, g.icpt, g.cap))
                at_a, at_b = sl * a + ic, sl * b + ic
                per = np.minimum(cp, np.maximum(at_a, at_b))
                parts = (w @ at_a, w @ at_b, w @ cp, w @ per)
                best = parts if best is None else tuple(x + y for x, y in zip(best, parts))
            sa, sb, sc, sp = best  # (K + 1, n) each
            per_piece = np.minimum(np.minimum(np.maximum(sa, sb), sc), sp)
            bound = per_piece.max(axis=1)
            ex = sign * (self.cte0[:, None] + self.H @ self.dgrid)  # (K + 1, M)
            m = int(np.unravel_index(np.argmax(ex), ex.shape)[1])
            sides.append(self._side(sign, bound, np.full(self.K, self.grid[m])))
        return CteOutcome("square", sides[0], sides[1], time.perf_counter() - t0, {"exact": False})

    def coupled(self, cls: ProfileClass) -> CteOutcome:
        """rate, segments, onset, clearing, monotone: a programme per tick (see the module)."""
        t0 = time.perf_counter()
        kinds = ("onset", "clearing") if cls.kind == "monotone" else (cls.kind,)
        param = cls.param / self.ticks_per_pose if cls.kind == "rate" else cls.param
        per_tick = replace(cls, param=param)  # the class on the tick chain
        sides, info = [], {"horizon_tail_m": TAIL_M}
        big = np.maximum(self.up, self.dn)
        for sign in (1.0, -1.0):
            free = self.free_bound(sign)
            upper = sign * self.cte0 + free + self.env
            order = np.argsort(-upper, kind="stable")
            best, best_prof, solved = -np.inf, np.zeros(self.K), 0
            bound = free.copy()  # per tick; the solved ticks get their programme's value
            for k in order:
                if k == 0 or upper[k] <= best:
                    break
                if solved >= MAX_SOLVES:
                    info["unsolved_from_triangle"] = True
                    break
                w = sign * self.H[k]
                # the horizon: the first j0 ticks, whose weight sums to at most TAIL_M, are free
                pre = np.concatenate([[0.0], np.cumsum((np.abs(w) * big)[:k])])
                j0 = min(max(int(np.searchsorted(pre, TAIL_M, side="right")) - 1, 0), k - 1)
                win = np.arange(j0, k)
                wp, wm = np.maximum(w, 0), np.maximum(-w, 0)
                rest = np.ones(self.K, dtype=bool)
                rest[win] = False
                tail = float(wp[rest] @ self.up[rest] + wm[rest] @ self.dn[rest])
                g = _weighted(self.gp, self.gm, w, win)
                val, prof = -np.inf, None
                for kind in kinds:
                    r = dp.maximise(g, kind, param, limit=400_000)
                    if r.value > val:
                        val, prof = r.value, r.profile
                solved += 1
                bound[k] = val + tail
                total = sign * self.cte0[k] + bound[k] + self.env[k]
                if total > best:
                    full = np.empty(self.K)
                    full[win] = prof
                    full[:j0] = prof[0]  # constant extension keeps the profile in the class
                    full[k:] = prof[-1]
                    best, best_prof = total, full
            # every unsolved tick keeps its triangle bound (it bounds every class)
            side = self._side(sign, bound, per_tick.project(best_prof), solved)
            sides.append(side)
        return CteOutcome(cls.name, sides[0], sides[1], time.perf_counter() - t0, info)

    def solve(self, cls: ProfileClass) -> CteOutcome:
        if cls.window is not None:
            raise ValueError(f"{cls.name}: the CTE criterion has no windowed classes (it is "
                             f"local already: every tick's CTE is its own criterion)")
        if cls.kind == "circle":
            return self.circle()
        if cls.kind == "free":
            return self.triangle()
        if cls.kind == "single":
            return self.square()
        return self.coupled(cls)


def brute_force_free(H, cte0, lo, hi) -> tuple[float, float]:
    """max_k and min_k of cte0 + H d over every vertex d_j in {lo_j, hi_j} (tiny K only)."""
    import itertools

    K = H.shape[1]
    best_hi, best_lo = -np.inf, np.inf
    for bits in itertools.product((0, 1), repeat=K):
        d = np.where(np.array(bits, dtype=bool), hi, lo)
        c = cte0 + H @ d
        best_hi, best_lo = max(best_hi, c.max()), min(best_lo, c.min())
    return float(best_hi), float(best_lo)


__all__ = ["CteOutcome", "CteProblem", "CteSide", "brute_force_free", "piece_max"]
