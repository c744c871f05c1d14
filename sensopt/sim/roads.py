"""Roads: closed loops of straights and arcs, with a lane cross-section and markings.

A :class:`Route` is a closed centreline (the centre of the ego lane) built from
:class:`Straight` and :class:`Arc` pieces. Two of its straights are sized so that the loop
closes exactly. For any station it gives the centreline point, heading and curvature; for
any ground point the nearest station and the signed cross-track error (left positive).

The cross-section (lateral offset u from the ego-lane centre, left positive) follows a
two-lane-each-way road driven on the right: a solid white edge line at the ego lane's right
(u = -1.75 m), a shoulder and grass beyond it; a 3 m-on / 9 m-off white dashed divider at
u = +1.75 m; a double yellow centre line at u = +5.25 m; the opposing lanes and their solid
edge line at u = +12.25 m; shoulder, grass.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..vehicle.defaults import LANE_WIDTH_M as LANE_WIDTH  # noqa: F401 (the lane of every route)
from ..core.errors import SensoptError


class RouteError(SensoptError, ValueError):
    """A route that cannot be built or is unknown (one-line message)."""


@dataclass(frozen=True)
class Straight:
    length: float


@dataclass(frozen=True)
class Arc:
    radius: float
    angle: float  # radians, positive turns left

    @property
    def length(self) -> float:
        return abs(self.angle) * self.radius


@dataclass(frozen=True)
class Marking:
    offset: float  # lateral centre of the line, m (left positive)
    width: float
    colour: str  # "white" or "yellow"
    dash_on: float = 0.0  # 0: solid
    dash_off: float = 0.0


@dataclass(frozen=True)
class CrossSection:
    """Where asphalt, shoulder and paint lie across the road, relative to the ego lane centre."""

    asphalt: tuple = (-1.75, 12.25)  # lanes: ego lane, the lane to its left, two opposing
    shoulder: tuple = (-4.25, 14.75)
    markings: tuple = (
        Marking(-1.75, 0.15, "white"),
        Marking(1.75, 0.15, "white", 3.0, 9.0),
        Marking(5.25 - 0.12, 0.10, "yellow"),
        Marking(5.25 + 0.12, 0.10, "yellow"),
        Marking(8.75, 0.15, "white", 3.0, 9.0),
        Marking(12.25, 0.15, "white"),
    )


@dataclass(frozen=True)
class Route:
    name: str
    pieces: tuple
    section: CrossSection = field(default_factory=CrossSection)
    # derived, per piece: start station, start point, start heading
    _starts: tuple = field(init=False, repr=False, compare=False)
    _closure: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        x = y = psi = s = 0.0
        starts = []
        for p in self.pieces:
            starts.append((s, x, y, psi))
            if isinstance(p, Straight):
                if p.length <= 0:
                    raise RouteError(f"route {self.name}: a straight of length {p.length} m")
                x += p.length * math.cos(psi)
                y += p.length * math.sin(psi)
            else:
                if p.radius <= 0 or p.angle == 0:
                    raise RouteError(f"route {self.name}: an arc of radius {p.radius} m, angle {p.angle}")
                sgn = math.copysign(1.0, p.angle)
                cx, cy = x - sgn * p.radius * math.sin(psi), y + sgn * p.radius * math.cos(psi)
                psi2 = psi + p.angle
                x, y = cx + sgn * p.radius * math.sin(psi2), cy - sgn * p.radius * math.cos(psi2)
                psi = psi2
            s += p.length
        object.__setattr__(self, "_starts", tuple(starts))
        # a loop turns through +2 pi (anticlockwise) or -2 pi (a reversed one)
        object.__setattr__(self, "_closure", (x, y, math.remainder(psi, 2 * math.pi)))

    @property
    def piece_starts(self) -> tuple:
        """Per piece: (start station, start x, start y, start heading)."""
        return self._starts

    # ------------------------------------------------------------------ summary numbers
    @property
    def length(self) -> float:
        return sum(p.length for p in self.pieces)

    @property
    def closure_error(self) -> float:
        x, y, dpsi = self._closure
        return max(math.hypot(x, y), abs(dpsi))

    @property
    def straight_fraction(self) -> float:
        return sum(p.length for p in self.pieces if isinstance(p, Straight)) / self.length

    @property
    def min_radius(self) -> float:
        return min(p.radius for p in self.pieces if isinstance(p, Arc))

    def reversed(self) -> "Route":
        """The loop driven the other way round: from the far end of the first piece (a
        straight on every built-in route, so a lap again starts on a straight), the pieces
        in reverse order, each arc of the same radius turning the other way, with the same
        right-hand cross-section. Its curvature at reverse station ``s`` is minus the
        forward curvature at ``length(first piece) - s`` (modulo the length)."""
        pieces = (self.pieces[0],) + tuple(reversed(self.pieces[1:]))
        flipped = tuple(Arc(p.radius, -p.angle) if isinstance(p, Arc) else p for p in pieces)
        return Route(reverse_name(self.name), flipped, self.section)

    # ------------------------------------------------------------------ along the route
    def centre(self, station):
        """(x, y, heading, curvature) at stations (any shape; wrapped onto the loop)."""
        s = np.mod(np.asarray(station, dtype=np.float64), self.length)
        x = np.empty_like(s)
        y = np.empty_like(s)
        psi = np.empty_like(s)
        k = np.zeros_like(s)
        bounds = [st[0] for st in self._starts] + [self.length]
        for i, p in enumerate(self.pieces):
            s0, x0, y0, p0 = self._starts[i]
            m = (s >= s0) & (s < bounds[i + 1]) if i < len(self.pieces) - 1 else (s >= s0)
            d = s[m] - s0
            if isinstance(p, Straight):
                x[m] = x0 + d * math.cos(p0)
                y[m] = y0 + d * math.sin(p0)
                psi[m] = p0
            else:
                sgn = math.copysign(1.0, p.angle)
                cx, cy = x0 - sgn * p.radius * math.sin(p0), y0 + sgn * p.radius * math.cos(p0)
                a = p0 + sgn * d / p.radius
                x[m] = cx + sgn * p.radius * np.sin(a)
                y[m] = cy - sgn * p.radius * np.cos(a)
                psi[m] = a
                k[m] = sgn / p.radius
        return x, y, np.mod(psi + math.pi, 2 * math.pi) - math.pi, k

    def project(self, x, y):
        """Nearest centreline point of ground points: (station, signed CTE, heading, curvature).

        The CTE is positive when the point lies left of the direction of travel.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        best_d = np.full(x.shape, np.inf)
        st = np.zeros(x.shape)
        cte = np.zeros(x.shape)
        head = np.zeros(x.shape)
        curv = np.zeros(x.shape)
        for i, p in enumerate(self.pieces):
            s0, x0, y0, p0 = self._starts[i]
            if isinstance(p, Straight):
                c, sn = math.cos(p0), math.sin(p0)
                along = np.clip((x - x0) * c + (y - y0) * sn, 0.0, p.length)
                px, py = x0 + along * c, y0 + along * sn
                lat = -(x - px) * sn + (y - py) * c
                d = np.hypot(x - px, y - py)
                s_here, h_here, k_here = s0 + along, p0, 0.0
            else:
                sgn = math.copysign(1.0, p.angle)
                cx, cy = x0 - sgn * p.radius * math.sin(p0), y0 + sgn * p.radius * math.cos(p0)
                # angle of the point about the centre, measured like the arc's parameter
                ang = np.arctan2(x - cx, -(y - cy)) if sgn > 0 else np.arctan2(-(x - cx), y - cy)
                rel = np.mod(sgn * (ang - p0) + math.pi, 2 * math.pi) - math.pi  # in [-pi, pi)
                rel = np.clip(rel, 0.0, abs(p.angle))
                a = p0 + sgn * rel
                px = cx + sgn * p.radius * np.sin(a)
                py = cy - sgn * p.radius * np.cos(a)
                lat = -(x - px) * np.sin(a) + (y - py) * np.cos(a)
                d = np.hypot(x - px, y - py)
                s_here, h_here, k_here = s0 + rel * p.radius, a, sgn / p.radius
            better = d < best_d
            best_d = np.where(better, d, best_d)
            st = np.where(better, s_here, st)
            cte = np.where(better, lat, cte)
            head = np.where(better, h_here, head)
            curv = np.where(better, k_here, curv)
        return st, cte, np.mod(head + math.pi, 2 * math.pi) - math.pi, curv


def closed_route(name: str, template: list, unknown: tuple[int, int]) -> Route:
    """Size the two straights at ``unknown`` (template indices) so that the loop closes.

    The template's arcs must turn through +2 pi in total and the two unknown straights must
    not be parallel; the others keep their lengths.
    """
    turn = sum(p.angle for p in template if isinstance(p, Arc))
    if abs(turn - 2 * math.pi) > 1e-9:
        raise RouteError(f"route {name}: arcs turn through {math.degrees(turn):.3f} deg, not 360")
    pieces = list(template)
    for i in unknown:
        pieces[i] = Straight(1.0)
    base = Route(name, tuple(pieces))
    gap = np.array(base._closure[:2])
    cols = []
    for i in unknown:
        psi = base._starts[i][3]
        cols.append([math.cos(psi), math.sin(psi)])
    A = np.array(cols).T
    if abs(np.linalg.det(A)) < 1e-9:
        raise RouteError(f"route {name}: the two straights sized for closure are parallel")
    extra = np.linalg.solve(A, -gap)
    for i, e in zip(unknown, extra):
        if 1.0 + e <= 0:
            raise RouteError(f"route {name}: closing the loop needs a straight of length {1.0 + e:.2f} m")
        pieces[i] = Straight(1.0 + float(e))
    route = Route(name, tuple(pieces))
    if route.closure_error > 1e-9:
        raise RouteError(f"route {name}: does not close ({route.closure_error:.3g} m)")
    return route


def highway() -> Route:
    """A highway loop of gentle curves: radii 50-63 m, about 53% straight, two S-bends."""
    d = math.radians
    return closed_route("highway", [
        Straight(0.0), Arc(60.0, d(90)), Straight(0.0), Arc(50.0, d(60)), Arc(63.0, d(-30)),
        Arc(55.0, d(60)), Straight(200.0), Arc(55.0, d(90)), Straight(75.0), Arc(63.0, d(60)),
        Arc(63.0, d(-30)), Arc(55.0, d(60)),
    ], unknown=(0, 2))


def arterial() -> Route:
    """An urban arterial: long straights, tight corners (radius 22-27 m), about 76% straight."""
    d = math.radians
    return closed_route("arterial", [
        Straight(0.0), Arc(25.0, d(90)), Straight(0.0), Arc(22.0, d(90)), Straight(150.0),
        Arc(27.0, d(90)), Straight(60.0), Arc(24.0, d(-90)), Straight(40.0), Arc(24.0, d(90)),
        Straight(50.0), Arc(25.0, d(90)),
    ], unknown=(0, 2))


def tiny() -> Route:
    """A short loop (about 370 m) for tests and quick builds: four 90 deg arcs of 30 m."""
    d = math.radians
    return closed_route("tiny", [
        Straight(0.0), Arc(30.0, d(90)), Straight(0.0), Arc(30.0, d(90)), Straight(50.0),
        Arc(30.0, d(90)), Straight(40.0), Arc(30.0, d(90)),
    ], unknown=(0, 2))


ROUTES = {"highway": highway, "arterial": arterial, "tiny": tiny}
REVERSE = "-reverse"  # a route name with this suffix is that route driven the other way round

# Why the reverse direction is not the opposing carriageway: that lane lies 10.5 m left of
# the ego lane, inside every left turn, so the arterial's 22 m corners become 11.5 m ones,
# which neither the expert nor the teacher takes at 20 mph through the honest loop
# (measured: worst |CTE| 1.06 m and 1.19 m against the 0.668 m budget). The reversed loop
# keeps the radii and the right-hand cross-section; it is the course's mirror image in
# plan, driven on the right, not the same tarmac.


DIRECTIONS = ("forward", "reverse")


@dataclass(frozen=True)
class Tour:
    """The loops a study drives one after the other: its route in each of its directions.

    A point of the tour is ``(k, station)`` on ``routes[k]``, or one *tour station*
    ``offsets[k] + station`` in [0, length): the first loop's stations, then the second's
    shifted by the first loop's length."""

    directions: tuple
    routes: tuple

    @staticmethod
    def of(route: str, directions=("forward",)) -> "Tour":
        d = tuple(directions) if isinstance(directions, (list, tuple)) else None
        if not d or any(x not in DIRECTIONS for x in d) or len(set(d)) != len(d):
            raise RouteError(f"directions must be a non-empty list of distinct names from "
                             f"{', '.join(DIRECTIONS)}; got {directions!r}")
        forward = get_route(route)
        return Tour(d, tuple(forward if x == "forward" else forward.reversed() for x in d))

    @property
    def offsets(self) -> tuple:
        out, at = [], 0.0
        for r in self.routes:
            out.append(at)
            at += r.length
        return tuple(out)

    @property
    def lengths(self) -> tuple:
        return tuple(r.length for r in self.routes)

    @property
    def length(self) -> float:
        return float(sum(self.lengths))

    def split(self, tour_station):
        """(loop index, station on that loop) of tour stations in [0, length)."""
        q = np.asarray(tour_station, dtype=np.float64)
        k = np.clip(np.searchsorted(np.asarray(self.offsets), q, side="right") - 1, 0, len(self.routes) - 1)
        return k, q - np.asarray(self.offsets)[k]


def reverse_name(name: str) -> str:
    return name[: -len(REVERSE)] if name.endswith(REVERSE) else name + REVERSE


def get_route(name: str) -> Route:
    base = name[: -len(REVERSE)] if isinstance(name, str) and name.endswith(REVERSE) else name
    try:
        route = ROUTES[base]()
    except (KeyError, TypeError):
        have = ", ".join(f"{r}, {r}{REVERSE}" for r in ROUTES)
        raise RouteError(f"unknown route {name!r}; available: {have}") from None
    return route.reversed() if base != name else route
