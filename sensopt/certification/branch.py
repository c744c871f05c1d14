"""Adaptive branch and bound over s: refine per-pose pieces until the criterion's gap closes.

For one profile class and one side (the largest or the smallest road average), each round

1. maximises the pieces' bound over the class exactly (``criterion.profile.maximise``): the
   certified value U and the profile s* that attains it;
2. replays s* on the real network in float64: an exhibited value, and per pose the excess
   of the bound over the true deviation at s*_p (never negative, or the engine is unsound);
3. stops when U - L <= gap, where L is the best exhibited value of any replayed member of
   the class; otherwise splits, at every pose whose excess exceeds half the gap, the piece
   s*_p lies in, and goes again.

So only the poses that matter are refined, at the strengths that matter: for one common
strength, the pieces around the common s*; for a free profile, each pose's own argmax.
Every round's U is a sound bound, so the smallest seen is kept (splitting can loosen a
piece's linear bound in places even though it never loosens its box). The search is
anytime: a budget of pieces or seconds ends it with U, L and the gap reached.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..bounds import PieceSet, SegmentBounder
from ..core import params
from ..core.timing import timed
from ..criterion.profile import Maximum, ProfileClass, maximise
from ..core.verdict import SoundnessError
from .witness import Replay

CONVERGED, BUDGET, STALLED, UNREFINED = "converged", "budget", "stalled", "not refined"


@dataclass(frozen=True)
class Budget:
    """How far to refine: the gap to reach and what may be spent reaching it (per case)."""

    gap: float  # absolute, steering units
    max_pieces: int | None = None  # all poses together; None: 64 per pose
    time_limit: float | None = 600.0  # seconds per case
    parts: int = 2  # children per split
    min_width: float = 1e-9  # pieces narrower than this are not split again
    refine: bool = True  # False: solve once on the initial pieces (the seed paper's method)

    def __post_init__(self):
        params.positive("gap", self.gap)
        if self.max_pieces is not None:
            params.whole("max_pieces", self.max_pieces, 1)
        if self.time_limit is not None:
            params.positive("time_limit", self.time_limit, "seconds", allow_inf=True)
        params.whole("parts", self.parts, 2)
        params.positive("min_width", self.min_width)

    def as_dict(self) -> dict:
        return {"gap": self.gap, "max_pieces": self.max_pieces, "time_limit_s": self.time_limit,
                "parts": self.parts, "min_width": self.min_width, "refine": self.refine}


@dataclass(frozen=True)
class Side:
    """One side of one class: the certified bound and the best exhibited value, signed as
    the deviation itself (the lower side's values are lower bounds on the minimum)."""

    cert: float
    exh: float
    witness: np.ndarray
    window: tuple | None
    status: str
    iterations: int
    seconds: float
    solver: str
    solver_status: str
    initial: float  # the certified value on the pieces this side started from
    info: dict = field(default_factory=dict)


def _bar(desc: str):
    """A progress bar of branch-and-bound rounds (tqdm on stderr, removed when done)."""
    from tqdm import tqdm

    return tqdm(desc=desc, unit=" rounds", leave=False, dynamic_ncols=True)


def window_mean(dev: np.ndarray, W: int | None):
    """(worst, start) of the mean of dev over W consecutive poses (W None: all)."""
    if W is None or W >= dev.size:
        return float(dev.mean()), 0
    c = np.concatenate([[0.0], np.cumsum(dev)])
    m = (c[W:] - c[:-W]) / W
    i = int(m.argmax())
    return float(m[i]), i


def worth_splitting(excess: np.ndarray, gap: float) -> np.ndarray:
    """Which poses to split: the fewest, largest excess first, that leave the others' mean
    excess at most half the gap.

    The round's certified value is the mean over the window of the pieces' bounds at s*,
    and its replay the mean of the deviations there, so U - L is at most the mean excess.
    Splitting only these (rather than every pose whose excess passes a fixed threshold)
    spends pieces where the gap is; the half left to the split poses is what their
    children must close. Always at least the largest."""
    e = np.maximum(np.asarray(excess, dtype=np.float64), 0.0)
    order = np.argsort(-e, kind="stable")
    left = e.sum() - np.cumsum(e[order])  # the excess of the poses not split, after k + 1
    k = int(np.argmax(left <= gap * e.size / 2)) + 1
    want = np.zeros(e.size, dtype=bool)
    want[order[:k]] = True
    return want


class Refinement:
    """The shared state of one case's branch and bound: pieces, replays, budget."""

    def __init__(self, network, family, bounder: SegmentBounder, pieces: PieceSet,
                 budget: Budget, solver: str = "dp", solver_options: dict | None = None):
        self.network, self.family, self.bounder = network, family, bounder
        self.pieces = pieces
        self.budget = budget
        self.solver = solver
        self.options = dict(solver_options or {})
        if budget.time_limit is not None:  # a MILP back end stops there with its dual bound
            self.options.setdefault("time_limit", budget.time_limit)
        self.f0 = bounder.f0
        self.replays: dict = {}
        self._memo: dict = {}
        self._dev: dict = {}  # (pose, strength) -> D_p(s), float64 on the original network
        P = family.P
        self.best = {1.0: (np.full(P, -np.inf), np.zeros(P)), -1.0: (np.full(P, -np.inf), np.zeros(P))}
        self.t0 = time.perf_counter()
        self.max_pieces = budget.max_pieces or 64 * P
        self.progress = False  # a bar per class and side on stderr (certify_case's progress)

    # -- exhibited values ---------------------------------------------------------------
    def exhibit(self, profile) -> Replay:
        profile = np.clip(np.asarray(profile, dtype=np.float64), 0.0, 1.0)
        key = profile.tobytes()
        r = self.replays.get(key)
        if r is None:
            r = self._replay(profile)
            self.replays[key] = r
            for sign, (val, at) in self.best.items():
                better = sign * r.deviations > val
                val[better] = sign * r.deviations[better]
                at[better] = profile[better]
        return r

    @timed("replay")
    def _replay(self, profile: np.ndarray) -> Replay:
        """A float64 replay on the original network; D_p depends on (p, s_p) alone, so only
        the poses whose strength has not been evaluated before are run again."""
        missing = [p for p in range(profile.size) if (p, profile[p]) not in self._dev]
        if missing:
            idx = np.array(missing)
            with torch.no_grad():
                x = self.family.images(profile[idx, None], poses=idx)
                f = self.network.forward(x).cpu().numpy().reshape(-1)
            for p, v in zip(missing, f - self.f0[idx]):
                self._dev[(p, profile[p])] = float(v)
        dev = np.array([self._dev[(p, profile[p])] for p in range(profile.size)])
        return Replay(profile, dev, float(dev.mean()))

    def exhibited(self, cls: ProfileClass, sign: float):
        """(value, profile, window) of the best replayed member of ``cls``, signed as sign*D."""
        W = cls.window
        if cls.kind == "free":  # separable: every pose's best strength seen so far
            val, at = self.best[sign]
            v, st = window_mean(val, W)
            prof = at.copy()
            return v, prof, (None if W is None else (st, st + W))
        best = (-np.inf, None, None)
        for key, r in self.replays.items():
            memo = (cls, sign, key)
            if memo not in self._memo:
                self._memo[memo] = self._value(cls, sign, r)
            v, st = self._memo[memo]
            if st is not None and v > best[0]:
                best = (v, r.profile, None if W is None else (st, st + W))
        return best

    def _value(self, cls, sign, r):
        """(value, window start) of one replay as a member of ``cls``; start None: not one."""
        W = cls.window
        if W is None:
            return (float(sign * r.mean), 0) if cls.contains(r.profile) else (-np.inf, None)
        if cls.base.contains(r.profile):  # every window of a member is a member
            return window_mean(sign * r.deviations, W)
        return self._member_windows(cls, sign, r)

    def _member_windows(self, cls, sign, r):
        W = cls.window
        ok = cls.base.window_members(r.profile, W)
        if not ok.any():
            return (-np.inf, None)
        means = np.array([float(sign * r.deviations[st:st + W].mean()) for st in np.flatnonzero(ok)])
        k = int(means.argmax())  # the first of equal ones, as a scan in order keeps
        return (float(means[k]), int(np.flatnonzero(ok)[k]))

    def _spent(self) -> bool:
        tl = self.budget.time_limit
        return (self.pieces.N >= self.max_pieces
                or (tl is not None and time.perf_counter() - self.t0 >= tl))

    # -- one class, one side ------------------------------------------------------------
    def _max(self, cls, sign, g=None) -> Maximum:
        g = self.pieces.upper(sign) if g is None else g
        return maximise(g, cls, self.solver, **self.options)

    def _member(self, cls: ProfileClass, m: Maximum) -> np.ndarray:
        if m.window is None:
            return cls.project(m.profile)
        st, en = m.window
        prof = np.zeros_like(m.profile)
        prof[st:en] = cls.base.project(m.profile[st:en])
        return prof

    def run(self, cls: ProfileClass, sign: float) -> Side:
        t0 = time.perf_counter()
        gap = self.budget.gap
        U, it, status, initial = np.inf, 0, None, None
        m_best = None
        bar = _bar(f"{cls.name} {'hi' if sign > 0 else 'lo'}") if self.progress and self.budget.refine else None
        while True:
            g = self.pieces.upper(sign)
            m = self._max(cls, sign, g)
            if initial is None:
                initial = m.value
            if m.value < U:
                U, m_best = m.value, m
            r = self.exhibit(self._member(cls, m))
            L, _, _ = self.exhibited(cls, sign)
            if bar is not None:
                bar.update()
                bar.set_postfix_str(f"gap {(U - L) / gap:.3g} x target, {self.pieces.N} pieces")
            if U - L <= gap:
                status = CONVERGED
                break
            if not self.budget.refine:
                status = UNREFINED
                break
            if self._spent():
                status = BUDGET
                break
            it += 1
            lo, hi = m.window if m.window is not None else (0, g.P)
            poses = np.arange(lo, hi)
            bound_at = g.value_at(m.profile)[poses]
            true_at = sign * r.deviations[poses]
            # the replay is of the projected profile; excess is measured where both agree
            same = r.profile[poses] == np.clip(m.profile[poses], 0.0, 1.0)
            excess = bound_at - true_at
            if np.any(same & (excess < -1e-9)):
                p = poses[same][int(excess[same].argmin())]
                raise SoundnessError(
                    f"{cls.name}: the bound at pose {p}, s = {m.profile[p]:.9g} is below the "
                    f"network's deviation by {-excess[same].min():.3g}")
            want = worth_splitting(excess, gap)
            idx = g.piece_index(m.profile)[poses[want]]
            order = np.argsort(-excess[want])
            idx = idx[order]
            wide = (self.pieces.b[idx] - self.pieces.a[idx]) > self.budget.min_width
            idx = idx[wide]
            room = (self.max_pieces - self.pieces.N) // max(self.budget.parts - 1, 1)
            idx = idx[:max(room, 0)]
            if idx.size == 0:
                status = STALLED if not wide.any() else BUDGET
                break
            self.pieces = self.pieces.split(idx, self.bounder, self.budget.parts)
        if bar is not None:
            bar.close()
        L, prof, window = self.exhibited(cls, sign)
        if L > U:
            raise SoundnessError(f"{cls.name}: exhibited {sign * L:.9g} escapes certified {sign * U:.9g}")
        return Side(cert=sign * U, exh=sign * L, witness=prof, window=window, status=status,
                    iterations=it, seconds=time.perf_counter() - t0, solver=m_best.solver,
                    solver_status=m_best.status, initial=sign * initial, info=dict(m_best.info))

    def _whole_route(self, cls: ProfileClass, sign: float, L, prof, window):
        """A windowed class's witness made a member of its base class over the whole route.

        Outside its worst window the window's edge strengths are held; constant ends keep
        every class (one strength, rate-limited, K segments, monotone), and the window's
        values, hence its mean, are unchanged. The whole profile is replayed, so the value
        reported is its worst window (its own window, or a worse one).
        """
        W = cls.window
        if W is None or window is None or cls.kind == "free" or prof is None:
            return L, prof, window
        st, en = window
        full = np.asarray(prof, dtype=np.float64).copy()
        full[:st], full[en:] = full[st], full[en - 1]
        if not cls.base.contains(full):
            raise SoundnessError(f"{cls.name}: the extended witness is not a member of {cls.base.name}")
        v, start = self._value(cls, sign, self.exhibit(full))
        if v < L - 1e-12:
            raise SoundnessError(f"{cls.name}: the extended witness lost its window's value")
        return v, full, (start, start + W)

    def recheck(self, cls: ProfileClass, sign: float, side: Side) -> Side:
        """Re-solve on the final pieces (refined by every class since): keep the tighter."""
        m = self._max(cls, sign)
        L, prof, window = self._whole_route(cls, sign, *self.exhibited(cls, sign))
        U = min(sign * side.cert, m.value)
        if L > U:
            raise SoundnessError(f"{cls.name}: exhibited {sign * L:.9g} escapes certified {sign * U:.9g}")
        status = side.status
        if status != UNREFINED and U - L <= self.budget.gap:
            status = CONVERGED
        return Side(cert=sign * U, exh=sign * L, witness=prof, window=window, status=status,
                    iterations=side.iterations, seconds=side.seconds, solver=side.solver,
                    solver_status=side.solver_status, initial=side.initial, info=side.info)
