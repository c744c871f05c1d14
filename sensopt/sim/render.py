"""Camera and renderer of the built-in world: a flat ground plane, a road, a sky.

A pinhole :class:`Camera` sits at the car's position (``forward_m`` ahead of it), ``height_m``
above the ground plane z = 0, and looks along the car's yaw, pitched down by
``pitch_deg``; the horizontal field of view is ``fov_deg``. Pixel (row v, column u) is the
ray through the pixel centre (v + 0.5, u + 0.5); with ``supersample = k`` a pixel is the
mean of the k x k rays through the centres of its k x k sub-pixels. Rays above the horizon
see the sky; every other ray hits the ground, and the ground point is coloured by what lies
there:

* within ``BAND`` metres of the route (the nearest route piece, as in
  :meth:`Route.project`): the cross-section at the point's lateral offset u -- grass,
  shoulder, asphalt, white and yellow paint (dashes where ``station % (on + off) < on``);
* farther from the route: grass;
* beyond ``DRAW_DISTANCE`` (250 m, horizontal distance from the camera): a uniform distant
  ground colour ``FAR_GROUND`` (a hazy grass).

Asphalt, shoulder, grass and paint carry a little texture: value noise from an integer
hash of the 0.1 m and 1 m world grid cells holding the point, a pure function of the
world position. The condition (:mod:`sensopt.sim.conditions`) then sets the light:
Koschmieder fog along the ray, the night's ambient light and headlights, the low sun's tint
and tree-line shadows. Values are clipped to [0, 1].

:func:`render_frame` renders one full frame (3, height, width); :func:`render_crop` renders
only the rows of a :class:`CropSpec` for a batch of poses and area-downsamples them with
:func:`sensopt.captures.preprocess.area_weights`, exactly as cropping and downsampling the full frame
would. Both are deterministic (no random state) and share one per-ray code path.

Speed: the rays of a camera and their pose-independent quantities (ground distances, fog
transmittance, headlight irradiance) are cached; per pose only the ray's world position,
the projection onto the route pieces that can matter (for each image row, those that pass
within ``BAND`` of the row's ground footprint) and the shading are computed, in chunks of
rows that stay in the CPU cache.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..captures.preprocess import area_weights
from .conditions import Clear, ConditionError, Fog, LowSun, Night, get_condition
from .roads import Route, Straight, get_route
from ..core.errors import SensoptError

__all__ = [
    "BAND",
    "Camera",
    "CropSpec",
    "DRAW_DISTANCE",
    "FAR_GROUND",
    "MATERIALS",
    "RenderError",
    "downsample",
    "render_crop",
    "render_frame",
]

DRAW_DISTANCE = 250.0  # m, horizontal distance from the camera; beyond: FAR_GROUND
BAND = 24.0  # m; ground farther than this from every route piece is plain grass

#: Diffuse colours (RGB in [0, 1]) of the ground materials, and their texture amplitude.
MATERIALS = {
    "grass": (0.27, 0.41, 0.17),
    "shoulder": (0.52, 0.49, 0.44),
    "asphalt": (0.29, 0.29, 0.31),
    "white": (0.92, 0.92, 0.90),
    "yellow": (0.88, 0.71, 0.15),
}
TEXTURE = {"grass": 0.14, "shoulder": 0.10, "asphalt": 0.07, "white": 0.03, "yellow": 0.03}
FAR_GROUND = (0.42, 0.50, 0.40)  # distant ground, hazy grass
SKY_HORIZON, SKY_ZENITH = (0.78, 0.85, 0.93), (0.36, 0.56, 0.88)
SUNSET_HORIZON, SUNSET_ZENITH = (0.98, 0.76, 0.55), (0.42, 0.53, 0.78)
NIGHT_SKY = (0.03, 0.04, 0.08)
HEADLIGHT_COLOUR = (1.0, 0.96, 0.86)  # warm white
SKYLIGHT_COLOUR = (0.86, 0.94, 1.12)  # the bluish light in a shadow

_GRASS, _SHOULDER, _ASPHALT, _WHITE, _YELLOW, _FAR = range(6)
_ORDER = ("grass", "shoulder", "asphalt", "white", "yellow")
_ALBEDO = np.array([MATERIALS[m] for m in _ORDER] + [FAR_GROUND]).T.copy()  # (3, 6)
_AMPLITUDE = np.array([TEXTURE[m] for m in _ORDER] + [0.0])
_PAINT = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 0.0])

_LUT_STEP = 0.001  # m, lateral resolution of the cross-section lookup
_SAMPLE_STEP = 2.0  # m, spacing of the route samples used to find the pieces that matter
_CHUNK = 16384  # rays per chunk
_TREE_SPACING = 6.0  # m (adjusted so that a whole number fits the route)
_CLEARING_BLOCK = 60.0  # m
_TREE_PRESENT, _CLEARING = 0.85, 0.3  # probability of a tree in a cell, of a clearing in a block


class RenderError(SensoptError, ValueError):
    """Bad camera, crop or pose (one line)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def _positive_int(where, name, v):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise RenderError(f"{where}: {name} must be a positive integer, got {v!r}")
    return int(v)


def _finite(where, name, v, lo=None, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise RenderError(f"{where}: {name} must be a finite number, got {v!r}")
    v = float(v)
    if (lo is not None and v <= lo) or (hi is not None and v >= hi):
        raise RenderError(f"{where}: {name} must lie in ({lo}, {hi}), got {v}")
    return v


@dataclass(frozen=True)
class Camera:
    """Pinhole camera on the car: image size, horizontal field of view, mounting."""

    width: int = 640
    height: int = 480
    fov_deg: float = 90.0  # horizontal
    height_m: float = 1.5  # above the ground
    pitch_deg: float = 0.0  # positive looks down
    forward_m: float = 0.0  # ahead of the car's position

    def __post_init__(self):
        w = "camera"
        object.__setattr__(self, "width", _positive_int(w, "width", self.width))
        object.__setattr__(self, "height", _positive_int(w, "height", self.height))
        object.__setattr__(self, "fov_deg", _finite(w, "fov_deg", self.fov_deg, 0.0, 180.0))
        object.__setattr__(self, "height_m", _finite(w, "height_m", self.height_m, 0.0))
        object.__setattr__(self, "pitch_deg", _finite(w, "pitch_deg", self.pitch_deg, -90.0, 90.0))
        object.__setattr__(self, "forward_m", _finite(w, "forward_m", self.forward_m))

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2)


@dataclass(frozen=True)
class CropSpec:
    """Full-frame rows [r0, r1) (all columns), area-downsampled to ``size`` = (W, H)."""

    rows: tuple = (240, 450)
    size: tuple = (84, 28)
    supersample: int = 1  # each full-frame pixel is the mean of k x k rays

    def __post_init__(self):
        w = "crop"
        try:
            r0, r1 = self.rows
            sw, sh = self.size
        except (TypeError, ValueError):
            raise RenderError(f"{w}: rows and size must be pairs, got {self.rows!r}, {self.size!r}") from None
        if isinstance(r0, bool) or isinstance(r1, bool) or not all(
            isinstance(r, (int, np.integer)) for r in (r0, r1)
        ) or not 0 <= r0 < r1:
            raise RenderError(f"{w}: rows must be integers [r0, r1) with 0 <= r0 < r1, got {self.rows!r}")
        object.__setattr__(self, "rows", (int(r0), int(r1)))
        object.__setattr__(self, "size", (_positive_int(w, "size[0]", sw), _positive_int(w, "size[1]", sh)))
        object.__setattr__(self, "supersample", _positive_int(w, "supersample", self.supersample))


# ------------------------------------------------------------------------------ hashing


_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(n) for n in (30, 27, 31, 11))


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64 finalizer, in place on a uint64 array."""
    h ^= h >> _S30
    h *= _M2
    h ^= h >> _S27
    h *= _M3
    h ^= h >> _S31
    return h


def _cells(v: np.ndarray, scale: float) -> np.ndarray:
    return np.floor(v * scale).astype(np.int64).view(np.uint64)


def _noise2(x: np.ndarray, y: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Value in [-1, 1) of the world grid cell (1 / scale m) holding each point."""
    h = _cells(x, scale) * _M1
    h += _cells(y, scale) * _M2
    h += np.uint64(seed)
    _mix(h)
    return (h >> _S11).astype(np.float64) * (2.0 ** -52) - 1.0


def _hash_ints(i: np.ndarray, seed: int) -> np.ndarray:
    h = i.astype(np.int64).view(np.uint64) * _M1
    h += np.uint64(seed)
    return _mix(h)


def _bits(h: np.ndarray, shift: int) -> np.ndarray:
    """16 bits of a hash as a uniform number in [0, 1)."""
    return ((h >> np.uint64(shift)) & np.uint64(0xFFFF)).astype(np.float64) * (1.0 / 65536.0)


# ------------------------------------------------------------------------------ the route


class _RouteData:
    """Per-piece constants, route samples and the cross-section lookup of one route."""

    def __init__(self, route: Route):
        self.length = route.length
        self.pieces = []
        for p, (s0, x0, y0, p0) in zip(route.pieces, route.piece_starts):
            if isinstance(p, Straight):
                self.pieces.append((0, s0, x0, y0, math.cos(p0), math.sin(p0), p.length))
            else:
                sgn = math.copysign(1.0, p.angle)
                R, A = p.radius, abs(p.angle)
                cx, cy = x0 - sgn * R * math.sin(p0), y0 + sgn * R * math.cos(p0)
                e0x, e0y = sgn * math.sin(p0), -sgn * math.cos(p0)  # centre -> start, unit
                self.pieces.append((1, s0, cx, cy, e0x, e0y, -sgn * e0y, sgn * e0x, R, A,
                                    math.cos(A), math.sin(A), sgn, math.cos(p0), math.sin(p0)))
        sx, sy, sid = [], [], []
        for i, p in enumerate(route.pieces):
            s0 = route.piece_starts[i][0]
            n = max(2, int(math.ceil(p.length / _SAMPLE_STEP)) + 1)
            x, y, _, _ = route.centre(s0 + np.linspace(0.0, p.length, n))
            sx.append(x), sy.append(y), sid.append(np.full(n, i))
        self.sx, self.sy, self.sid = np.concatenate(sx), np.concatenate(sy), np.concatenate(sid)
        # cross-section lookup on [-BAND, BAND): base material and dash pattern (0 = none)
        sec = route.section
        n = int(round(2 * BAND / _LUT_STEP))
        u = -BAND + (np.arange(n) + 0.5) * _LUT_STEP
        base = np.full(n, _GRASS, dtype=np.intp)
        base[(u >= sec.shoulder[0]) & (u < sec.shoulder[1])] = _SHOULDER
        base[(u >= sec.asphalt[0]) & (u < sec.asphalt[1])] = _ASPHALT
        dash = np.zeros(n, dtype=np.int8)
        self.patterns = []  # (on, period, colour id)
        for mk in sec.markings:
            on = np.abs(u - mk.offset) <= mk.width / 2
            colour = _WHITE if mk.colour == "white" else _YELLOW
            if mk.dash_on > 0 and mk.dash_off > 0:
                key = (float(mk.dash_on), float(mk.dash_on + mk.dash_off), colour)
                if key not in self.patterns:
                    self.patterns.append(key)
                dash[on] = self.patterns.index(key) + 1
            else:
                base[on] = colour
                dash[on] = 0
        self.base, self.dash = base, dash
        self.lut_n = n
        self.tree_spacing = self.length / max(1, round(self.length / _TREE_SPACING))
        self.block = self.length / max(1, round(self.length / _CLEARING_BLOCK))


@lru_cache(maxsize=8)
def _route_data(route: Route) -> _RouteData:
    return _RouteData(route)


# ------------------------------------------------------------------------------ the rays


class _Grid:
    """The rays of full-frame rows [r0, r1) at k x k rays per pixel (pose independent)."""

    def __init__(self, camera: Camera, r0: int, r1: int, k: int):
        self.key = (camera, r0, r1, k)
        f = camera.focal
        th = math.radians(camera.pitch_deg)
        cth, sth = math.cos(th), math.sin(th)
        vv = (np.arange(r0 * k, r1 * k, dtype=np.float64) + 0.5) / k
        uu = (np.arange(camera.width * k, dtype=np.float64) + 0.5) / k
        yd = (vv - 0.5 * camera.height) / f  # image down
        xr = (uu - 0.5 * camera.width) / f  # image right
        down = sth + cth * yd  # downward component of the ray (fwd, left, up) = (cth - sth yd, -xr, -down)
        self.shape = (len(vv), len(uu))
        self.n_sky = int(np.count_nonzero(down <= 1e-12))  # sky rows are the top ones
        g = slice(self.n_sky, None)
        t = camera.height_m / down[g]  # ray parameter at the ground
        self.F = t * (cth - sth * yd[g])  # forward ground distance of each ground row
        self.W = t * np.max(np.abs(xr))  # largest |lateral| in each ground row
        self.left = (-t)[:, None] * xr[None, :]
        norm = np.sqrt(1.0 + xr[None, :] ** 2 + yd[:, None] ** 2)
        self.ray = t[:, None] * norm[g]  # distance along the ray to the ground point
        self.far = (self.F[:, None] ** 2 + self.left ** 2) > DRAW_DISTANCE ** 2
        self.skip = np.abs(self.F) > DRAW_DISTANCE  # whole row beyond the draw distance
        self.sin_elev = np.clip(-down[: self.n_sky, None] / norm[: self.n_sky], 0.0, 1.0)
        self.rows_per_chunk = max(1, _CHUNK // len(uu))
        # car-frame ground coordinates (for the headlights)
        self.car_fwd = camera.forward_m + self.F
        ok = ~self.skip
        self.Fmin = float(self.F[ok].min()) if ok.any() else 0.0
        self.Fmax = float(self.F[ok].max()) if ok.any() else 0.0
        self.Wmax = float(self.W[ok].max()) if ok.any() else 0.0
        self.F_rel = np.where(self.skip, np.inf, self.F)
        for a in (self.F, self.W, self.left, self.ray, self.far, self.sin_elev):
            a.setflags(write=False)


@lru_cache(maxsize=8)
def _grid(camera: Camera, r0: int, r1: int, k: int) -> _Grid:
    return _Grid(camera, r0, r1, k)


def _sky(grid: _Grid, cond) -> np.ndarray:
    e = np.sqrt(grid.sin_elev)
    if isinstance(cond, Fog):
        return np.broadcast_to(np.array(cond.airlight)[:, None, None], (3,) + e.shape)
    if isinstance(cond, Night):
        return np.broadcast_to(np.array(NIGHT_SKY)[:, None, None], (3,) + e.shape)
    lo, hi = (SUNSET_HORIZON, SUNSET_ZENITH) if isinstance(cond, LowSun) else (SKY_HORIZON, SKY_ZENITH)
    return np.stack([a + (b - a) * e for a, b in zip(lo, hi)])


@lru_cache(maxsize=4)
def _fog(camera, r0, r1, k, cond: Fog):
    """Transmittance and the airlight term per ground ray."""
    grid = _grid(camera, r0, r1, k)
    T = np.exp(-cond.density * grid.ray)
    AT = np.stack([a * (1.0 - T) for a in cond.airlight])
    return T, AT


@lru_cache(maxsize=4)
def _headlights(camera, r0, r1, k, cond: Night) -> np.ndarray:
    """Headlight irradiance (daylight units) per ground ray, both lamps."""
    grid = _grid(camera, r0, r1, k)
    b = math.radians(cond.aim_down_deg)
    h = cond.lamp_height_m
    vx = (grid.car_fwd - cond.lamp_forward_m)[:, None]
    E = np.zeros(grid.left.shape)
    for side in (1.0, -1.0):
        vy = grid.left - side * cond.lamp_half_track_m
        r2 = vx * vx + vy * vy + h * h
        r = np.sqrt(r2)
        cosang = np.clip((vx * math.cos(b) + h * math.sin(b)) / r, -1.0, 1.0)
        ang = np.degrees(np.arccos(cosang))
        E += cond.headlight_power * np.exp(-((ang / cond.headlight_spread_deg) ** 2)) / r2
    return E


# ------------------------------------------------------------------------------ per pose


def _relevant(rd: _RouteData, grid: _Grid, xc, yc, c, s):
    """Route pieces that pass within BAND of each ground row: (piece ids, (n, rows) bool)."""
    dx, dy = rd.sx - xc, rd.sy - yc
    Fp, Lp = dx * c + dy * s, np.abs(dy * c - dx * s)
    m = BAND + _SAMPLE_STEP  # samples are at most a half step from any point of a piece
    keep = (Fp >= grid.Fmin - m) & (Fp <= grid.Fmax + m) & (Lp <= grid.Wmax + m)
    if not keep.any():
        return np.zeros(0, dtype=np.intp), np.zeros((0, len(grid.F)), dtype=bool)
    ids, Fk, Lk = rd.sid[keep], Fp[keep], Lp[keep]
    near = (np.abs(grid.F_rel[:, None] - Fk[None, :]) <= m) & (Lk[None, :] <= grid.W[:, None] + m)
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    return ids[starts], np.logical_or.reduceat(near, starts, axis=1).T


def _project(rd, ids, rel, X, Y, need_heading):
    """Nearest piece within BAND: (d^2, lateral, station, cos heading, sin heading)."""
    shape = X.shape
    bd2 = np.full(shape, BAND * BAND)
    lat = np.full(shape, -BAND)
    st = np.zeros(shape)
    hc = np.zeros(shape) if need_heading else None
    hs = np.zeros(shape) if need_heading else None
    if len(ids):
        anyr = rel.any(axis=1)
        first = rel.argmax(axis=1)
        last = rel.shape[1] - rel[:, ::-1].argmax(axis=1)
    for j in range(len(ids)):
        if not anyr[j]:
            continue
        sl = slice(int(first[j]), int(last[j]))
        x, y = X[sl], Y[sl]
        P = rd.pieces[ids[j]]
        if P[0] == 0:
            _, s0, x0, y0, c, s, L = P
            dx, dy = x - x0, y - y0
            along = dx * c
            along += dy * s
            lt = dy * c
            lt -= dx * s
            ac = np.clip(along, 0.0, L)
            e = along - ac
            d2 = e * e
            d2 += lt * lt
            m = d2 < bd2[sl]
            ac += s0
            np.copyto(bd2[sl], d2, where=m)
            np.copyto(lat[sl], lt, where=m)
            np.copyto(st[sl], ac, where=m)
            if need_heading:
                np.copyto(hc[sl], c, where=m)
                np.copyto(hs[sl], s, where=m)
        else:
            _, s0, cx, cy, e0x, e0y, q0x, q0y, R, A, cA, sA, sgn, cp, sp = P
            dx, dy = x - cx, y - cy
            ux = dx * e0x
            ux += dy * e0y
            uy = dx * q0x
            uy += dy * q0y
            r = np.sqrt(dx * dx + dy * dy)
            rel_a = np.arctan2(uy, ux)
            before, after = rel_a < 0.0, rel_a > A
            w = np.where(before, ux, r)
            wend = ux * cA
            wend += uy * sA
            np.copyto(w, wend, where=after)
            t = r - R
            d2 = t * t
            d2 += (2.0 * R) * (r - w)
            m = d2 < bd2[sl]
            lt = (R - w) * sgn
            stn = np.clip(rel_a, 0.0, A)
            stn *= R
            stn += s0
            np.copyto(bd2[sl], d2, where=m)
            np.copyto(lat[sl], lt, where=m)
            np.copyto(st[sl], stn, where=m)
            if need_heading:
                rinv = 1.0 / np.maximum(r, 1e-12)
                cr = np.where(before, 1.0, ux * rinv)
                sr = np.where(before, 0.0, uy * rinv)
                np.copyto(cr, cA, where=after)
                np.copyto(sr, sA, where=after)
                # heading = p0 + sgn * rel
                np.copyto(hc[sl], cp * cr - (sgn * sp) * sr, where=m)
                np.copyto(hs[sl], sp * cr + (sgn * cp) * sr, where=m)
    return bd2, lat, st, hc, hs


def _tree_shadow(rd, cond: LowSun, valid, lat, st, hc, hs):
    """True where the ray toward the sun passes a roadside tree line below the treetops."""
    az = math.radians(cond.azimuth_deg)
    caz, saz = math.cos(az), math.sin(az)
    along = caz * hc + saz * hs  # sun direction in the road frame: along the road, to the left
    leftw = saz * hc - caz * hs
    uR, uL = cond.tree_offsets_m
    right = leftw < 0.0  # the sun is to the right: the right tree line stands in its way
    dist = np.where(right, lat - uR, uL - lat)
    inside = valid & (lat > uR) & (lat < uL)
    tau = dist / np.maximum(np.abs(leftw), 1e-9)  # horizontal run to the tree line
    need = tau * math.tan(math.radians(cond.altitude_deg))  # height of the sun ray there
    sx = st + tau * along  # station where the ray crosses the tree line
    sx -= np.floor(sx * (1.0 / rd.length)) * rd.length
    side = right.astype(np.int64)
    cell = np.floor(sx * (1.0 / rd.tree_spacing)).astype(np.int64)
    h = _hash_ints(cell * 2 + side, 0x51ED)
    block = _hash_ints(np.floor(sx * (1.0 / rd.block)).astype(np.int64) * 2 + side, 0xC1EA)
    radius = rd.tree_spacing * (0.32 + 0.18 * _bits(h, 16))  # crown half-width along the line
    centre = (cell + 0.5) * rd.tree_spacing
    z = (sx - centre) / radius
    crown = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    height = cond.tree_height_m * (0.75 + 0.5 * _bits(h, 32)) * crown
    present = (_bits(h, 48) < _TREE_PRESENT) & (_bits(block, 20) >= _CLEARING)
    return inside & present & (need < height)


def _shade_rows(rd, grid, cond, pose, camera, out):
    """Radiance (3, rows, cols) of all rays of the grid at one pose, into ``out``."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    xc, yc = x + camera.forward_m * c, y + camera.forward_m * s
    ns = grid.n_sky
    if ns:
        out[:, :ns] = _sky(grid, cond)
    ids, rel = _relevant(rd, grid, xc, yc, c, s)
    need_heading = isinstance(cond, LowSun)
    if isinstance(cond, Fog):
        T, AT = _fog(*grid.key, cond)
    elif isinstance(cond, Night):
        E = _headlights(*grid.key, cond)
    n = len(grid.F)
    step = grid.rows_per_chunk
    for g0 in range(0, n, step):
        g1 = min(n, g0 + step)
        rows = slice(g0, g1)
        left = grid.left[rows]
        F = grid.F[rows, None]
        X = left * (-s)
        X += F * c + xc
        Y = left * c
        Y += F * s + yc
        bd2, lat, st, hc, hs = _project(rd, ids, rel[:, rows], X, Y, need_heading)
        idx = lat + BAND
        idx *= 1.0 / _LUT_STEP
        idx = np.minimum(idx.astype(np.intp), rd.lut_n - 1)
        mat = rd.base[idx]
        if rd.patterns:
            dash = rd.dash[idx]
            for j, (on, period, colour) in enumerate(rd.patterns, start=1):
                sel = dash == j
                if sel.any():
                    ph = st - np.floor(st * (1.0 / period)) * period
                    sel &= ph < on
                    mat[sel] = colour
        far = grid.far[rows]
        mat[far] = _FAR
        tex = _noise2(X, Y, 10.0, 0x7E11)
        tex *= 0.7
        tex += 0.3 * _noise2(X, Y, 1.0, 0xC0A5)
        tex *= _AMPLITUDE[mat]
        tex += 1.0
        if isinstance(cond, Night):
            g = _PAINT[mat]
            g *= cond.retroreflect
            g += 1.0
            g *= E[rows]
        elif isinstance(cond, LowSun):
            shade = _tree_shadow(rd, cond, (bd2 < BAND * BAND) & ~far, lat, st, hc, hs)
        o = out[:, ns + g0: ns + g1]
        for ch in range(3):
            v = _ALBEDO[ch][mat]
            v *= tex
            if isinstance(cond, Fog):
                v *= T[rows]
                v += AT[ch][rows]
            elif isinstance(cond, Night):
                v *= cond.ambient + HEADLIGHT_COLOUR[ch] * g
            elif isinstance(cond, LowSun):
                v *= np.where(shade, cond.shadow * SKYLIGHT_COLOUR[ch], cond.tint[ch])
            o[ch] = v
    np.clip(out, 0.0, 1.0, out=out)
    return out


def _as_condition(condition):
    if isinstance(condition, str):
        return get_condition(condition)
    if isinstance(condition, (Clear, Fog, Night, LowSun)):
        return condition
    raise ConditionError(f"condition must be a name or a condition object, got {type(condition).__name__}")


def _as_route(route):
    if isinstance(route, str):
        return get_route(route)
    if isinstance(route, Route):
        return route
    raise RenderError(f"route must be a Route or a route name, got {type(route).__name__}")


def _as_poses(poses, single=False):
    p = np.asarray(poses, dtype=np.float64)
    if single:
        if p.shape != (3,):
            raise RenderError(f"pose must be (x, y, yaw), got shape {p.shape}")
        p = p[None]
    elif p.ndim == 1 and p.shape == (3,):
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise RenderError(f"poses must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise RenderError("poses hold non-finite values")
    return p


def _render_rows(route, pose, cond, camera, r0, r1, k):
    """Pixels of full-frame rows [r0, r1), all columns, k x k rays each: (3, r1 - r0, width)."""
    grid = _grid(camera, r0, r1, k)
    rays = np.empty((3,) + grid.shape)
    _shade_rows(_route_data(route), grid, cond, tuple(float(v) for v in pose), camera, rays)
    if k == 1:
        return rays
    acc = None
    for i in range(k):
        for j in range(k):
            part = rays[:, i::k, j::k]
            acc = part.copy() if acc is None else acc + part
    acc *= 1.0 / (k * k)
    return acc


def downsample(frames: np.ndarray, size) -> np.ndarray:
    """Area-average the last two axes (h, w) to size = (W, H) with ``area_weights``."""
    x = np.asarray(frames, dtype=np.float64)
    mh = area_weights(x.shape[-2], int(size[1]))
    mw = area_weights(x.shape[-1], int(size[0]))
    return np.matmul(np.matmul(mh, x), mw.T)


def render_frame(route, pose, condition, camera: Camera = Camera(), supersample: int = 1) -> np.ndarray:
    """The full camera frame at pose (x, y, yaw): float64 (3, height, width) in [0, 1]."""
    route, cond = _as_route(route), _as_condition(condition)
    k = _positive_int("render_frame", "supersample", supersample)
    p = _as_poses(pose, single=True)[0]
    return _render_rows(route, p, cond, camera, 0, camera.height, k)


def render_crop(route, poses, condition, crop: CropSpec = CropSpec(), camera: Camera = Camera()) -> np.ndarray:
    """Steering crops at poses (N, 3): float64 (N, 3, H, W) in [0, 1].

    Equal (to float rounding) to ``render_frame(...)[:, r0:r1, :]`` area-downsampled to
    ``crop.size``, with ``crop.supersample`` squared rays per full-frame pixel.
    """
    route, cond = _as_route(route), _as_condition(condition)
    p = _as_poses(poses)
    r0, r1 = crop.rows
    if r1 > camera.height:
        raise RenderError(f"crop rows {crop.rows} reach past the frame height {camera.height}")
    W, H = crop.size
    out = np.empty((len(p), 3, H, W))
    for i in range(len(p)):
        rows = _render_rows(route, p[i], cond, camera, r0, r1, crop.supersample)
        out[i] = downsample(rows, crop.size)
    np.clip(out, 0.0, 1.0, out=out)
    return out
