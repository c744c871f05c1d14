"""A falsifier that drives: beam search in the real closed loop over a profile class.

The CTE certificate covers every strength profile of its class; a lap driven at one fixed
strength is one member of the class, not its worst. Here the class is searched in the world
itself (renderer, student, latency, actuator, tyres), from the lap's start state:

* a *decision* is taken every ``every`` ticks (default: the study's ticks per captured pose,
  so a decision is a pose of the class): each partial lap of the beam branches over the
  strengths its class allows next (the piece ends ``levels``; ``square`` keeps its first
  choice, ``circle`` is s = 1, ``rate:R`` also takes the farthest step R either way,
  ``segments:K`` counts its changes, the monotone classes keep their direction) and holds
  that strength until the next decision;
* every child is driven to the next decision, and the ``beam`` children with the largest
  worst |CTE| so far (ties: the larger |CTE| now) are kept; the constant profiles at the
  lowest and the highest level are always kept beside them, so the search's answer is never
  below the laps driven at one strength;
* a lap ends as ``sim.laps.drive`` ends it: when its travelled station reaches the loop's
  length, or its |CTE| exceeds ``stop_at``.

The result per class is the worst |CTE| found and the per-tick strengths that drove it: a
profile the world replays (``replay``) tick for tick. This is a search, so its value is a
lower bound on the class's worst driven |CTE| (what a certificate must be above), never a
bound on it.

Renders: the student sees ``(1 - s) clear + s cond``; at the piece ends s = 0 and s = 1 only
one of the two frames is rendered, and the process-wide render cache (``drive.CACHE``,
keyed by exact pose) shares the frames of children that are still in the same state.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..criterion.profile import ProfileClass, parse_profile
from ..sim.conditions import get_condition
from ..core.provenance import provenance
from ..sim.laps import LAP_OFFSETS, STOP_AT, _where, default_max_steps, start_states
from ..sim.plant import Plant
from ..sim.render import Camera
from ..sim.vehicle import cte_budget
from .drive import CACHE, _frames, _network

#: the classes the falsifier searches (whole lap; windowed classes are the next step)
SEARCHED = ("circle", "single", "free", "rate", "segments", "onset", "clearing", "monotone")
_SLACK = 1e-12  # a rate step of r (1 + _SLACK) is a step of r (rounding)


@dataclass(frozen=True)
class FalsifyOptions:
    """beam: partial laps kept per decision (besides the two constant ones). levels: the
    strengths a decision branches over. every: ticks between decisions (None: the study's
    ticks per captured pose)."""

    beam: int = 8
    levels: tuple = (0.0, 1.0)
    every: int | None = None

    def __post_init__(self):
        if isinstance(self.beam, bool) or not isinstance(self.beam, int) or self.beam < 1:
            raise ValueError(f"beam must be a whole number >= 1, got {self.beam!r}")
        lv = tuple(float(v) for v in self.levels)
        if not lv or any(not 0.0 <= v <= 1.0 for v in lv) or len(set(lv)) != len(lv):
            raise ValueError(f"levels must be distinct strengths in [0, 1], got {self.levels!r}")
        object.__setattr__(self, "levels", tuple(sorted(lv)))
        if self.every is not None and (isinstance(self.every, bool) or not isinstance(self.every, int)
                                       or self.every < 1):
            raise ValueError(f"every must be a whole number of ticks >= 1, got {self.every!r}")


@dataclass(frozen=True)
class Falsified:
    """The worst lap the search found for one class from one start state. ``s[k]`` is the
    strength the student saw at tick k (k < steps), read at ``station[k]`` (m, on the route
    searched); ``cte`` has steps + 1 entries. ``worst_cte_m`` is the search's objective, max
    |CTE| until the lap ends (a full traversal, or past ``STOP_AT``); a driven lap reports
    max |CTE| up to its first tick out of the lane (``worst_cte_to_fail_m``). ``constant``: the worst |CTE| of the laps held
    at the lowest and the highest level throughout (searched beside the beam)."""

    profile_class: str
    worst_cte_m: float
    leaves_lane: bool
    steps: int
    s: np.ndarray
    cte: np.ndarray
    row_ticks: int  # ticks simulated over every partial lap of the search
    renders: int
    seconds: float
    options: dict = field(default_factory=dict)
    station: np.ndarray = field(default_factory=lambda: np.zeros(0))
    constant: dict = field(default_factory=dict)
    budget_m: float = math.inf
    pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (steps + 1, 3)
    u: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (steps,) the commands
    monitored: dict = field(default_factory=dict)

    @property
    def fail_step(self) -> int | None:
        """The first tick out of the lane (None: the lap keeps it), as a driven lap's."""
        out = np.flatnonzero(np.abs(self.cte) > self.budget_m)
        return int(out[0]) if out.size else None

    @property
    def worst_cte_to_fail_m(self) -> float:
        """max |CTE| up to the first tick out of the lane: what ``world drive`` reports."""
        end = len(self.cte) if self.fail_step is None else self.fail_step + 1
        return float(np.max(np.abs(self.cte[:end])))

    def as_dict(self) -> dict:
        return {"profile_class": self.profile_class, "worst_cte_m": float(self.worst_cte_m),
                "leaves_lane": bool(self.leaves_lane), "steps": int(self.steps),
                "s": [float(v) for v in self.s], "cte_m": np.round(self.cte, 6).tolist(),
                "row_ticks": int(self.row_ticks), "renders": int(self.renders),
                "seconds": float(self.seconds), "options": dict(self.options),
                "station_m": [float(v) for v in self.station],
                "fail_step": self.fail_step, "worst_cte_to_fail_m": self.worst_cte_to_fail_m,
                "constant_worst_cte_m": {f"{k:g}": float(v) for k, v in self.constant.items()},
                "monitored": dict(self.monitored)}


class _Beam:
    """Partial laps in lockstep: plant states and, per row, its history."""

    def __init__(self, plant, route, start, n_rows: int):
        self.plant, self.route = plant, route
        self.ps = plant.start(np.repeat(np.asarray(start, dtype=np.float64)[None, :], n_rows, axis=0))
        st, cte = _where(route, self.ps.pose)
        self.last = st.copy()
        self.travelled = np.zeros(n_rows)
        self.st_hist = [[float(v)] for v in st]
        self.pose_hist = [[p.copy()] for p in self.ps.pose]
        self.u_hist = [[] for _ in range(n_rows)]
        self.s_hist = [[] for _ in range(n_rows)]
        self.cte_hist = [[float(c)] for c in cte]
        self.worst = np.abs(cte)
        self.now = np.abs(cte)
        self.done = np.zeros(n_rows, dtype=bool)

    def take(self, rows) -> None:
        rows = np.asarray(rows, dtype=np.int64)
        self.ps = self.ps.take(rows)
        self.last, self.travelled = self.last[rows].copy(), self.travelled[rows].copy()
        self.s_hist = [list(self.s_hist[i]) for i in rows]
        self.st_hist = [list(self.st_hist[i]) for i in rows]
        self.pose_hist = [list(self.pose_hist[i]) for i in rows]
        self.u_hist = [list(self.u_hist[i]) for i in rows]
        self.cte_hist = [list(self.cte_hist[i]) for i in rows]
        self.worst, self.now, self.done = self.worst[rows].copy(), self.now[rows].copy(), self.done[rows].copy()


def _choices(cls: ProfileClass, levels, s: float, changes: int, trend: int):
    """(strength, changes, trend) a row holding ``s`` may take at a decision after the first:
    the class's constraint between consecutive poses, over the piece ends ``levels`` (and,
    for a rate limit, the farthest step either way)."""
    k = cls.kind
    if k == "circle":
        return [(1.0, 0, 0)]
    if k == "single":
        return [(s, 0, 0)]
    if k == "free":
        return [(v, 0, 0) for v in levels]
    if k == "rate":
        r = float(cls.param) * (1 + _SLACK)
        cand = {v for v in levels if abs(v - s) <= r} | {min(1.0, s + float(cls.param)), max(0.0, s - float(cls.param))}
        return [(v, 0, 0) for v in sorted(cand)]
    if k == "segments":
        more = changes < int(cls.param) - 1
        return [(v, changes + (v != s), 0) for v in levels if v == s or more] + \
            ([] if s in levels else [(s, changes, 0)])
    up = k == "onset" or (k == "monotone" and trend >= 0)
    down = k == "clearing" or (k == "monotone" and trend <= 0)
    out = [(s, changes, trend)]
    out += [(v, changes, 1) for v in levels if v > s and up]
    out += [(v, changes, -1) for v in levels if v < s and down]
    return out


def falsify(spec, net, route, condition, profile_class, start, options: FalsifyOptions = FalsifyOptions(),
            stop_at: float = STOP_AT, max_steps: int | None = None, monitor=None) -> Falsified:
    """The worst |CTE| the beam search finds over ``profile_class`` (a name or a
    ProfileClass; see :data:`SEARCHED`) on ``route`` from the plant start state ``start``
    (x, y, yaw), for the float64 student ``net`` seeing the pixel blend of clear and
    ``condition`` (a name or a condition object), in the world study ``spec``'s loop.
    ``monitor(k, poses (M, 3), u (M,), s (M,)) -> (M,) bool``, if given, is called at every
    tick of every partial lap with the poses the student saw, its commands and strengths; the
    result counts the ticks it flags (``monitored``: ticks checked, ticks flagged, over every
    partial lap, and the flagged ticks of the lap reported)."""
    t0 = time.perf_counter()
    cls = parse_profile(profile_class) if isinstance(profile_class, str) else profile_class
    if cls.window is not None or cls.kind not in SEARCHED:
        raise ValueError(f"the falsifier searches {', '.join(SEARCHED)} (whole lap), not {cls.name}")
    every = options.every or spec.capture_every
    levels = options.levels
    clear = get_condition("clear")
    cond = get_condition(condition) if isinstance(condition, str) else condition
    cam = Camera()
    plant = Plant(spec.loop, spec.params)
    budget = cte_budget(params=spec.params)
    max_steps = default_max_steps(route, spec.params) if max_steps is None else max_steps
    length = route.length
    beam = _Beam(plant, route, start, 1)
    # per row: the strength it holds, its lane (0 searched, 1 and 2 the constant profiles at
    # the lowest and the highest level), its changes so far and its trend (monotone classes)
    current, lane = np.array([np.nan]), np.array([0])
    changes, trend = np.array([0]), np.array([0])
    renders0 = CACHE.misses
    row_ticks = 0
    flagged_total = 0
    flagged = np.array([0])
    for k in range(max_steps):
        live = np.flatnonzero(~beam.done)
        if live.size == 0:
            break
        if k % every == 0:  # a decision: every live row branches, then the beam is cut
            if k > 0:
                keep = _select(beam, lane, options.beam)
                beam.take(keep)
                current, lane, changes, trend = current[keep], lane[keep], changes[keep], trend[keep]
                flagged = flagged[keep]
            rows, new = [], []
            for i in range(len(current)):
                if beam.done[i] or lane[i] != 0:  # finished, or a constant lane: it holds
                    opts = [(current[i], changes[i], trend[i])]
                elif k == 0:
                    opts = [(1.0, 0, 0)] if cls.kind == "circle" else [(v, 0, 0) for v in levels]
                else:
                    opts = _choices(cls, levels, float(current[i]), int(changes[i]), int(trend[i]))
                for o in opts:
                    rows.append(i)
                    new.append((o, lane[i]))
            if k == 0 and cls.kind != "circle":
                # the constant profiles at the lowest and the highest level, kept throughout
                rows += [0, 0]
                new += [((levels[0], 0, 0), 1), ((levels[-1], 0, 0), 2)]
            beam.take(rows)
            flagged = flagged[np.asarray(rows, dtype=np.int64)]
            current = np.array([o[0] for o, _ in new], dtype=np.float64)
            changes = np.array([o[1] for o, _ in new])
            trend = np.array([o[2] for o, _ in new])
            lane = np.array([ln for _, ln in new])
            live = np.flatnonzero(~beam.done)
        row_ticks += live.size
        poses = beam.ps.pose[live].copy()
        x = _frames(route, poses, current[live], clear, cond, spec.crop, cam, False, CACHE)
        with torch.no_grad():
            u = np.asarray(net(torch.as_tensor(x)).numpy(), dtype=np.float64).reshape(-1)
        if monitor is not None:
            bad = np.asarray(monitor(k, poses, u, current[live]), dtype=bool)
            flagged[live] += bad
            flagged_total += int(bad.sum())
        beam.ps.put(live, plant.step(beam.ps.take(live), u))
        st, cte = _where(route, beam.ps.pose[live])
        beam.travelled[live] += np.mod(st - beam.last[live] + length / 2, length) - length / 2
        beam.last[live] = st
        for j, i in enumerate(live):
            c = float(cte[j])
            beam.s_hist[i].append(float(current[i]))
            beam.cte_hist[i].append(c)
            beam.st_hist[i].append(float(st[j]))
            beam.pose_hist[i].append(beam.ps.pose[i].copy())
            beam.u_hist[i].append(float(u[j]))
            beam.now[i] = abs(c)
            beam.worst[i] = max(beam.worst[i], abs(c))
            if abs(c) > stop_at or beam.travelled[i] >= length:
                beam.done[i] = True
    best = int(np.lexsort((beam.now, beam.worst))[-1])
    cte = np.asarray(beam.cte_hist[best])
    constant = {float(current[i]): float(beam.worst[i]) for i in np.flatnonzero(lane != 0)}
    if cls.kind == "circle":
        constant = {1.0: float(beam.worst[best])}
    return Falsified(cls.name, float(beam.worst[best]), bool(beam.worst[best] > budget), len(cte) - 1,
                     np.asarray(beam.s_hist[best]), cte, row_ticks, CACHE.misses - renders0,
                     time.perf_counter() - t0,
                     {"beam": options.beam, "levels": list(levels), "every": every},
                     np.asarray(beam.st_hist[best][: len(cte) - 1]), constant, float(budget),
                     np.asarray(beam.pose_hist[best]), np.asarray(beam.u_hist[best]),
                     {"ticks": row_ticks, "flagged": flagged_total, "flagged_on_worst": int(flagged[best])}
                     if monitor is not None else {})


def _select(beam: _Beam, lane: np.ndarray, width: int) -> np.ndarray:
    """The rows kept at a decision: the constant lanes, and the ``width`` searched rows with
    the largest worst |CTE| (ties: the larger |CTE| now; then the earlier row)."""
    searched = np.flatnonzero(lane == 0)
    order = searched[np.lexsort((searched, -beam.now[searched], -beam.worst[searched]))]
    return np.concatenate([order[:width], np.flatnonzero(lane != 0)])


def replay(spec, net, route, condition, s, start, stop_at: float = STOP_AT) -> np.ndarray:
    """The CTE trace of driving the per-tick strengths ``s`` from ``start``: the very loop
    the falsifier drives (a found profile is reproduced tick for tick)."""
    s = np.asarray(s, dtype=np.float64)
    clear = get_condition("clear")
    cond = get_condition(condition) if isinstance(condition, str) else condition
    cam = Camera()
    plant = Plant(spec.loop, spec.params)
    beam = _Beam(plant, route, start, 1)
    length = route.length
    for k in range(len(s)):
        x = _frames(route, beam.ps.pose.copy(), s[k:k + 1], clear, cond, spec.crop, cam, False, CACHE)
        with torch.no_grad():
            u = np.asarray(net(torch.as_tensor(x)).numpy(), dtype=np.float64).reshape(-1)
        beam.ps = plant.step(beam.ps, u)
        st, cte = _where(route, beam.ps.pose)
        beam.travelled += np.mod(st - beam.last + length / 2, length) - length / 2
        beam.last = st
        beam.cte_hist[0].append(float(cte[0]))
        if abs(cte[0]) > stop_at or beam.travelled[0] >= length:
            break
    return np.asarray(beam.cte_hist[0])


def profile_csv(tour, direction: str, station, s) -> str:
    """The text of a ``station,s`` table that ``world drive --profile FILE.csv`` reads: one
    knot at the tour station of every tick of the lap found in ``direction`` (the student
    reads a knot's strength exactly, so the drive replays the lap's strengths tick for
    tick), and on every other loop of the tour one knot at s = 0 (its laps are driven
    clear). Stations are written with every digit (``repr``), so they read back the same."""
    if direction not in tour.directions:
        raise ValueError(f"direction {direction!r} is not one of the tour's {', '.join(tour.directions)}")
    st, sv = np.asarray(station, dtype=np.float64), np.asarray(s, dtype=np.float64)
    if st.shape != sv.shape or st.ndim != 1 or st.size == 0:
        raise ValueError("need one station per strength, at least one")
    rows = []
    for d, at in zip(tour.directions, tour.offsets):
        if d == direction:
            rows += [(at + float(a), float(b)) for a, b in zip(st, sv)]
        else:
            rows.append((float(at), 0.0))
    rows.sort()
    if any(b[0] <= a[0] for a, b in zip(rows, rows[1:])):
        raise ValueError("the lap passes a station twice: not a profile along the road")
    return "station,s\n" + "".join(f"{a!r},{b!r}\n" for a, b in rows)


def falsify_case(built, student, condition, classes=("circle", "square", "triangle"),
                 options: FalsifyOptions = FalsifyOptions(), log=None) -> dict:
    """Every class of ``classes`` searched from every start of the world study's laps (its
    directions x ``LAP_OFFSETS[:laps]``): per class the worst lap found, with its direction,
    start offset, per-tick strengths and stations, and the worst of every start (JSON-ready,
    with the inputs' provenance). ``condition``: a name or a condition object. A class's
    worst is a lower bound on its worst driven |CTE| (a search), never a bound on it."""
    t0 = time.perf_counter()
    spec = built.config.spec
    name, net = _network(built, student)
    tour = spec.tour
    offsets = tuple(tuple(float(v) for v in o) for o in LAP_OFFSETS[: spec.laps])
    cond = get_condition(condition) if isinstance(condition, str) else condition
    out = {}
    for cname in classes:
        best, starts = None, []
        for direction, route in zip(tour.directions, tour.routes):
            for off in offsets:
                f = falsify(spec, net, route, cond, cname, start_states(route, [off])[0], options)
                where = {"direction": direction, "offset": {"lateral_m": off[0], "heading_rad": off[1]}}
                starts.append({**where, "worst_cte_m": f.worst_cte_m, "steps": f.steps,
                               "constant_worst_cte_m": f.as_dict()["constant_worst_cte_m"]})
                if best is None or f.worst_cte_m > best["worst_cte_m"]:
                    best = {**where, **f.as_dict()}
                if log:
                    log(f"{cname} {direction} {off[0]:+.2f} m: worst |CTE| {f.worst_cte_m:.3f} m "
                        f"({f.row_ticks} ticks, {f.renders} renders, {f.seconds:.0f} s)")
        best["starts"] = starts
        out[cname] = best
    budget = cte_budget(params=spec.params)
    files = (built.manifest or {}).get("files", {})
    cond_fields = {k: v for k, v in vars(cond).items() if isinstance(v, (int, float, str, bool))}
    return {"study": built.config.name, "student": name, "condition": type(cond).__name__.lower(),
            "condition_parameters": cond_fields, "budget_m": float(budget),
            "what": "worst |CTE| found by beam search in the world (a search: a lower bound on the "
                    "class's worst driven |CTE|, never a bound on it)",
            "classes": out, "leaves_lane": {c: r["leaves_lane"] for c, r in out.items()},
            "seconds": time.perf_counter() - t0,
            "provenance": provenance(
                inputs={"study": {"name": built.config.name, "digest": (built.manifest or {}).get("digest")},
                        "student": {"name": name, "sha256": files.get(f"{name}.pt")}},
                parameters={"options": {"beam": options.beam, "levels": list(options.levels),
                                        "every": options.every or spec.capture_every},
                            "classes": list(classes), "condition": cond_fields, "budget_m": float(budget),
                            "loop": spec.loop.as_dict(), "laps": spec.laps, "route": spec.route,
                            "stop_at_m": STOP_AT})}


__all__ = ["Falsified", "FalsifyOptions", "SEARCHED", "falsify", "falsify_case", "profile_csv", "replay"]
