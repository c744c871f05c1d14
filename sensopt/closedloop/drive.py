"""Driving a disturbance profile: a student drives the study's laps through a strength profile.

The certificate (``sensopt certify``) bounds a student over the family ``x_p(s)`` between
the clear and the condition frame of each captured pose, for whole classes of strength
profiles ``s``; this module *drives* one such profile in closed loop. A student of a
world study drives the study's standard laps (``LAP_OFFSETS[:spec.laps]`` start states,
the study's own loop ``spec.loop`` and vehicle ``spec.params``, the lane budget
``cte_budget(params=spec.params)``, :func:`.closedloop.drive`), and at every tick it sees
the frame rendered at the car's actual pose under strength ``s``, read from the profile at
the car's current route station:

* **pixel blend** (default): ``x = (1 - s) * clear + s * cond``, the clear and the
  condition crop rendered at the pose. In this form ``s = 0`` is exactly the clear frame
  and ``s = 1`` exactly the condition frame, bit for bit (``1 * a + 0 * b == a`` for finite
  pixels), so an ``s = 0`` drive is the clear closed-loop lap and an ``s = 1`` drive the
  condition lap (at those ends only the frame that is used is rendered). The blend is not
  clipped: it is a convex combination of pixels in [0, 1].
* **physical** (``physical=True``): the condition's own physical parameter at strength
  ``s`` (:func:`physical_condition`), rendered at the pose; ``s = 1`` is exactly the
  condition, ``s = 0`` renders like clear as nearly as the condition model allows.

Profiles (:func:`parse_profile_spec`, a :class:`Profile`):

* a constant, ``0.41`` (in [0, 1]);
* a witness of a certify result, ``result.json:CASE:CLASS[:lo|:hi]``, CASE ``model/condition``
  and CLASS one of the case's ``classes`` (``square``, ``triangle``, ``rate:0.1``, ...): the
  witness of the worse side (larger |exhibited|; ``witness_hi`` on a tie) or the side named.
  The witness gives one strength per captured pose; between captured poses it is
  interpolated linearly in route station (the captures' ``station``, modulo the route
  length, wrapping around the closed route from the last pose to the first). The result
  must verify (:func:`sensopt.core.storage.read_json`; ``trust_edited`` reads an edited one)
  and must be of this study's captures (same number of poses, and the same captures sha256
  where the result's provenance records one);
* a CSV ``station,s`` (stations in metres, strictly increasing and spanning less than the
  route length; at least one row), interpolated linearly and wrapped around the loop in the
  same way.

Every bad input is one line (:class:`DriveError`, a ``ValueError``). The profiles are read
by :mod:`sensopt.closedloop.profiles`.

Renders are cached (:class:`RenderCache`, keyed by route, condition, crop, camera and the
exact pose), so repeated drives that share poses (every drive's first tick, the laps of a
profile that is zero where another one is) render them once.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..core.names import safe_text
from ..core.provenance import provenance
from ..core.verdict import FAIL, PASS, REPRODUCIBILITY_MARGIN_M, case_verdict, lap_verdict
from ..sim.conditions import CONDITIONS, Clear, ConditionError, Fog, LowSun, Night, get_condition
from ..sim.laps import LAP_OFFSETS, _where, drive, start_states, ticks_within, worst_cte_after
from ..sim.plant import LoopSpec
from ..sim.render import Camera, render_crop
from ..sim.vehicle import VehicleParams, cte_budget
from .profiles import DriveError, Profile, _strength, _world_spec, parse_profile_spec, witness_profile

__all__ = [
    "DriveError",
    "DriveResult",
    "LapDrive",
    "Profile",
    "RenderCache",
    "check_condition",
    "check_student",
    "drive_profile",
    "drive_record",
    "format_drive",
    "parse_profile_spec",
    "physical_condition",
    "ticks_within",
    "witness_profile",
    "worst_cte_after",
]

OVERHEAD_DEG = 90.0  # the sun altitude of a low sun at strength 0: overhead, no long shadows
DAYLIGHT = 1.0  # the ambient light of a night at strength 0


# ------------------------------------------------------------------------------ conditions


def physical_condition(condition, s: float):
    """The condition at physical strength ``s`` in [0, 1]; ``s = 1`` is ``condition`` exactly.

    Every parameter moves as ``(1 - s) * at_zero + s * at_one`` (exact at both ends):

    * fog: density ``s * density`` (0: no extinction, every ground pixel as in clear); the
      airlight colour is kept;
    * night: ambient from daylight 1.0 to the night's ambient, headlight power ``s * power``
      (0: no headlight, so ambient 1.0 leaves every ground pixel as in clear);
    * low sun: altitude from 90 deg (overhead: the tree shadows have zero length) to the
      condition's altitude (shadow length ``tree_height / tan(altitude)``), light left in
      shadow from 1.0 to ``shadow`` and the sunlit tint from (1, 1, 1) to ``tint``; azimuth
      and trees are kept.

    At ``s = 0`` the ground is therefore rendered exactly as in clear; only the sky keeps
    the condition's colours (fog's airlight, the night sky, the sunset gradient), which the
    condition model cannot turn into the clear sky. A crop below the horizon (the studies'
    crops start at row 240, the horizon of a level camera, whose rays all hit the ground) is
    bit for bit the clear crop.
    """
    cond = get_condition(condition) if isinstance(condition, str) else condition
    s = _strength(s, "physical strength")

    def lerp(a, b):
        return (1.0 - s) * a + s * b

    if isinstance(cond, Clear):
        return cond
    if isinstance(cond, Fog):
        return replace(cond, density=s * cond.density)
    if isinstance(cond, Night):
        return replace(cond, ambient=min(1.0, lerp(DAYLIGHT, cond.ambient)),
                       headlight_power=s * cond.headlight_power)
    if isinstance(cond, LowSun):
        return replace(cond, altitude_deg=min(OVERHEAD_DEG, lerp(OVERHEAD_DEG, cond.altitude_deg)),
                       shadow=min(1.0, lerp(1.0, cond.shadow)),
                       tint=tuple(lerp(1.0, t) for t in cond.tint))
    raise DriveError(f"no physical strength mapping for condition {type(cond).__name__}")


def check_condition(condition: str):
    """The condition object of a name in ``CONDITIONS`` (one-line DriveError otherwise)."""
    if not isinstance(condition, str):
        raise DriveError(f"condition must be a name, got {type(condition).__name__}")
    try:
        return get_condition(condition)
    except ConditionError:
        raise DriveError(f"unknown condition {condition!r}; available: {', '.join(CONDITIONS)}") from None


def check_student(config, name) -> str:
    """``name`` when it is one of the study's students (one-line DriveError otherwise)."""
    spec = getattr(config, "spec", None)
    if not hasattr(spec, "route"):
        raise DriveError(f"study {getattr(config, 'name', '?')!r} is not a world study (it has no route to drive)")
    names = [s.name for s in spec.students]
    if name not in names:
        raise DriveError(f"study {config.name!r} has no student {name!r}; students: {', '.join(names)}")
    return name


# ------------------------------------------------------------------------------ rendering


class RenderCache:
    """Rendered crops keyed by (route, condition, crop, camera, exact pose bytes), LRU,
    at most ``max_bytes``. A crop is rendered per pose (:func:`render_crop` renders each pose
    on its own), so one taken from the cache is the one a fresh render gives."""

    def __init__(self, max_bytes: int = 256 << 20):
        self.max_bytes = int(max_bytes)
        self._store: OrderedDict = OrderedDict()
        self._bytes = 0
        self.hits = self.misses = 0

    def clear(self) -> None:
        self._store.clear()
        self._bytes = 0

    def crops(self, route, poses, condition, crop, camera) -> np.ndarray:
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        scene = (route, condition, crop, camera)
        keys = [(scene, p.tobytes()) for p in poses]
        out = np.empty((len(poses), 3, crop.size[1], crop.size[0]))
        missing = []
        for i, k in enumerate(keys):
            hit = self._store.get(k)
            if hit is None:
                missing.append(i)
            else:
                self._store.move_to_end(k)
                out[i] = hit
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        if missing:
            fresh = render_crop(route, poses[missing], condition, crop, camera)
            for i, img in zip(missing, fresh):
                out[i] = img
                self._put(keys[i], img)
        return out

    def _put(self, key, img) -> None:
        if img.nbytes > self.max_bytes:
            return
        img = img.copy()
        img.setflags(write=False)
        old = self._store.pop(key, None)
        if old is not None:
            self._bytes -= old.nbytes
        self._store[key] = img
        self._bytes += img.nbytes
        while self._bytes > self.max_bytes:
            _, dropped = self._store.popitem(last=False)
            self._bytes -= dropped.nbytes


CACHE = RenderCache()  # shared by every drive of this process


# ------------------------------------------------------------------------------ driving


@dataclass(frozen=True)
class LapDrive:
    """One lap. ``cte``, ``station`` and ``s`` have an entry per tick k = 0 .. steps (``s[k]``
    the strength read at the station of tick k: what the student saw there, for k < steps).
    ``worst_cte_m`` is max |cte| over ticks 0 .. fail_step (the whole lap when it passed);
    ``worst_cte_after_1s_m`` the same over ticks k >= ``skip`` (the first second, where the
    start offset dominates, left out; None when no such tick is left). ``margin_m``: the
    budget less max |cte| over every tick (negative once the lap left the lane); ``verdict``
    reads it (:func:`.closedloop.lap_verdict`: pass, fail, unfinished, or within the
    reproducibility margin)."""

    offset: tuple
    passed: bool
    worst_cte_m: float
    worst_cte_after_1s_m: float | None
    fail_step: int | None
    steps: int
    skip: int
    cte: np.ndarray
    station: np.ndarray  # on this lap's loop (not the tour station)
    s: np.ndarray
    direction: str = "forward"
    margin_m: float = math.nan

    @property
    def verdict(self) -> str:
        return lap_verdict(self.passed, self.fail_step, self.margin_m)

    def as_dict(self) -> dict:
        return {
            "direction": self.direction,
            "offset": {"lateral_m": float(self.offset[0]), "heading_rad": float(self.offset[1])},
            "verdict": self.verdict, "margin_m": float(self.margin_m),
            "passed": bool(self.passed), "worst_cte_m": float(self.worst_cte_m),
            "worst_cte_after_1s_m": None if self.worst_cte_after_1s_m is None else float(self.worst_cte_after_1s_m),
            "fail_step": self.fail_step, "steps": int(self.steps), "ticks_skipped_first_1s": int(self.skip),
            "cte_m": np.round(self.cte, 4).tolist(),
            "station_m": np.round(self.station, 3).tolist(),
            "s": [float(v) for v in self.s],
        }


@dataclass(frozen=True)
class DriveResult:
    """A drive of one profile: the study's laps, per lap a :class:`LapDrive`."""

    study: str
    route: str
    student: str
    condition: str
    physical: bool
    profile: Profile
    budget_m: float
    dt_s: float
    loop: dict
    laps: tuple
    seconds: float = 0.0
    renders: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(lap.passed for lap in self.laps)

    @property
    def verdict(self) -> str:
        """fail when a lap fails beyond the reproducibility margin, else within the margin
        when a lap is, else unfinished or pass (:func:`.closedloop.case_verdict`)."""
        return case_verdict(lap.verdict for lap in self.laps)

    @property
    def worst_cte_m(self) -> float:
        return max(lap.worst_cte_m for lap in self.laps)

    @property
    def worst_cte_after_1s_m(self) -> float | None:
        vals = [lap.worst_cte_after_1s_m for lap in self.laps if lap.worst_cte_after_1s_m is not None]
        return max(vals) if vals else None

    def as_dict(self) -> dict:
        return {
            "study": self.study, "route": self.route, "student": self.student,
            "condition": self.condition,
            "mode": "physical" if self.physical else "pixel blend (1 - s) * clear + s * cond",
            "physical": bool(self.physical), "profile": self.profile.as_dict(),
            "budget_m": float(self.budget_m), "dt_s": float(self.dt_s), "loop": dict(self.loop),
            "passed": bool(self.passed), "verdict": self.verdict, "worst_cte_m": float(self.worst_cte_m),
            "worst_cte_after_1s_m": self.worst_cte_after_1s_m,
            "laps": [lap.as_dict() for lap in self.laps],
            "seconds": float(self.seconds), "renders": dict(self.renders),
        }


def _network(built, student):
    """(name, float64 network) of a student name or an already loaded network."""
    if isinstance(student, str):
        check_student(built.config, student)
        return student, built.network(student)
    if not callable(student):
        raise DriveError(f"student must be a student name or a network, got {type(student).__name__}")
    return getattr(student, "name", "") or "network", student


def _frames(route, states, s, clear, cond, crop, camera, physical, cache):
    """The crops the student sees at ``states`` under strengths ``s`` (one per state)."""
    n = len(states)
    out = np.empty((n, 3, crop.size[1], crop.size[0]))
    if physical:
        for value in np.unique(s):  # one condition per distinct strength
            rows = np.flatnonzero(s == value)
            out[rows] = cache.crops(route, states[rows], physical_condition(cond, float(value)), crop, camera)
        return out
    zero, one = s == 0.0, s == 1.0
    mid = ~(zero | one)
    # (1 - s) * clear + s * cond is exactly clear at s = 0 and exactly cond at s = 1: the
    # frame multiplied by zero there is not rendered
    a = np.zeros_like(out)
    b = np.zeros_like(out)
    need_clear, need_cond = np.flatnonzero(~one), np.flatnonzero(~zero)
    if need_clear.size:
        a[need_clear] = cache.crops(route, states[need_clear], clear, crop, camera)
    if need_cond.size:
        b[need_cond] = cache.crops(route, states[need_cond], cond, crop, camera)
    out[zero] = a[zero]
    out[one] = b[one]
    if mid.any():
        w = s[mid][:, None, None, None]
        out[mid] = (1.0 - w) * a[mid] + w * b[mid]
    return out


def drive_profile(built, student, condition: str, profile, physical: bool = False, *,
                  trust_edited: bool = False, cache: RenderCache | None = None,
                  camera: Camera | None = None, max_steps: int | None = None, params: VehicleParams | None = None,
                  loop: LoopSpec | None = None, log=None) -> DriveResult:
    """Drive the study's laps with ``student`` seeing ``condition`` at the strengths of
    ``profile`` (a :class:`Profile`, or a spec for :func:`parse_profile_spec`).

    ``student``: a student name of the study (loaded as a float64 sensopt Network) or a
    loaded network (a callable from (N, 3, H, W) float64 tensors to steering).
    ``physical``: render the condition's physical parameter at strength s
    (:func:`physical_condition`) instead of blending pixels. ``cache``: the render cache
    (default: the module's :data:`CACHE`, shared by every call). ``max_steps``: stop every
    lap after that many ticks (unfinished: it does not pass); default a full traversal.
    ``params``, ``loop``: another vehicle or speed, and its loop (default the study's own
    ``spec.params`` and ``spec.loop``; :mod:`.redrive` makes them for a what-if); the lane
    budget is that vehicle's.
    """
    t0 = time.perf_counter()
    spec = _world_spec(built)
    cond = check_condition(condition)
    name, net = _network(built, student)
    profile = parse_profile_spec(profile, built, trust_edited=trust_edited)
    cache = CACHE if cache is None else cache
    camera = camera or Camera()
    tour = spec.tour
    params = spec.params if params is None else params
    loop = spec.loop if loop is None else loop
    crop = spec.crop
    budget = cte_budget(params=params)
    offsets = tuple(tuple(float(v) for v in o) for o in LAP_OFFSETS[: spec.laps])
    clear = get_condition("clear")
    hits0, misses0 = cache.hits, cache.misses
    skip = ticks_within(loop.dt)
    laps = []
    for direction, route, at in zip(tour.directions, tour.routes, tour.offsets):
        def policy(states, active_index, route=route, at=at):
            st, _ = _where(route, states)
            s = profile.s_at(at + st)
            x = _frames(route, states, s, clear, cond, crop, camera, physical, cache)
            with torch.no_grad():
                u = net(torch.as_tensor(x))
                return np.asarray(u.detach().cpu().numpy(), dtype=np.float64).reshape(-1)

        results = drive(route, policy, start_states(route, offsets), params, budget=budget, loop=loop,
                        max_steps=max_steps)
        laps += [LapDrive(off, r.passed, r.worst_cte, worst_cte_after(r.cte, r.fail_step, loop.dt),
                          r.fail_step, r.steps, skip, r.cte, r.station, profile.s_at(at + r.station),
                          direction, r.margin)
                 for off, r in zip(offsets, results)]
    seconds = time.perf_counter() - t0
    renders = {"rendered": cache.misses - misses0, "from_cache": cache.hits - hits0}
    result = DriveResult(built.config.name, spec.route, name, condition, bool(physical), profile, budget,
                         loop.dt, loop.as_dict(), tuple(laps), seconds, renders)
    if log:
        log(f"drove {len(laps)} laps of {name} in {condition} ({profile.describe()}) in {seconds:.1f} s")
    return result


def _word(verdict: str) -> str:
    return {PASS: "pass", FAIL: "FAIL"}.get(verdict, verdict)


def format_drive(result: DriveResult) -> str:
    """A short table: per lap its verdict and margin to the budget, worst |CTE| after 1 s and
    overall, fail step, s range."""
    head = ["lap", "direction", "offset", "result", "margin", "worst |CTE| after 1 s", "worst |CTE|", "fail step",
            "steps", "s range"]
    rows = []
    for i, lap in enumerate(result.laps):
        after = "-" if lap.worst_cte_after_1s_m is None else f"{lap.worst_cte_after_1s_m:.3f} m"
        s_used = lap.s[:-1] if len(lap.s) > 1 else lap.s
        rows.append([str(i), lap.direction, f"{lap.offset[0]:+.2f} m {math.degrees(lap.offset[1]):+.0f} deg",
                     _word(lap.verdict), f"{lap.margin_m:+.6f} m", after, f"{lap.worst_cte_m:.3f} m",
                     "-" if lap.fail_step is None else str(lap.fail_step), str(lap.steps),
                     f"[{float(np.min(s_used)):.3f}, {float(np.max(s_used)):.3f}]"])
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths))
    out = [f"{safe_text(result.student)} in {safe_text(result.condition)} "
           f"({'physical strength' if result.physical else 'pixel blend'}), {result.profile.describe()}; "
           f"budget {result.budget_m:.3f} m (a lap within {REPRODUCIBILITY_MARGIN_M:g} m of it: within "
           f"reproducibility margin), {1 / result.dt_s:g} Hz",
           line, "-" * len(line)]
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in rows]
    out.append(f"{_word(result.verdict).upper()}: worst |CTE| {result.worst_cte_m:.3f} m; "
               f"after the first second {'-' if result.worst_cte_after_1s_m is None else f'{result.worst_cte_after_1s_m:.3f} m'}")
    return "\n".join(out)


def drive_record(built, result: DriveResult, profile_spec, trust_edited: bool = False) -> dict:
    """The JSON record of a drive (``world drive --out``): the drive, and its provenance (the
    study's build, the student's and the captures' digests, the profile's source, the loop,
    the laps, the budget and the crop)."""
    config, profile = built.config, result.profile
    files = (built.manifest or {}).get("files", {})
    inputs = {"study": {"name": config.name, "digest": (built.manifest or {}).get("digest")},
              "student": {"name": result.student, "file": f"{result.student}.pt",
                          "sha256": files.get(f"{result.student}.pt")},
              "captures": {"sha256": files.get("captures.npz")}}
    if profile.kind == "witness":
        inputs["result"] = {k: profile.source.get(k) for k in ("path", "sha256", "case", "class", "side")}
    elif profile.kind == "csv":
        inputs["profile_csv"] = {k: profile.source.get(k) for k in ("path", "sha256")}
    spec = config.spec
    params = {"profile": profile_spec, "condition": result.condition, "physical": bool(result.physical),
              "trust_edited": bool(trust_edited), "route": spec.route, "loop": spec.loop.as_dict(),
              "laps": spec.laps, "budget_m": result.budget_m, "crop": {
                  "rows": list(spec.crop_rows), "size": list(spec.size), "supersample": spec.supersample}}
    return {"what": "sensopt world drive: a student's laps through a disturbance profile",
            "drive": result.as_dict(), "provenance": provenance(inputs, params)}
