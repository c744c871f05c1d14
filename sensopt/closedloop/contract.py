"""The contract tube: the lane certificate under a stated perception contract.

A strictly sound bound over the renderer is not useful here (per-pixel boxes over a pose
cell discard the correlations that keep the command small), so the closed loop is
certified *under a perception contract*, a stated, checked assumption about the policy:

    at tick k, for every pose within the box ``B_k`` around the nominal pose (lateral e,
    heading psi, longitudinal l in the nominal pose's own frame) and every strength s,
    u_k  in  f0_k + K_k . dp + D_k(s) +- w_k,

with ``f0_k`` the clear command at the nominal pose, ``K_k`` feedback gains, ``D_k(s)`` the
condition's deviation and ``w_k`` the contract's residual. What backs it (its *evidence*):

* ``K_k`` is fitted on a star design scaled to ``B_k`` (the nominal pose and +-each half
  width) and pooled over the ticks within ``pool`` of k on the same road piece; ``w_k`` is
  the largest residual of that fit over tick k's own design and ``fresh`` fresh random
  renders in ``B_k`` (:func:`fit_contract`; the fit does not depend on the condition);
* ``D_k(s)`` is bounded by the bound engine at the nominal frame and at ``d_poses`` sample
  poses in ``B_k`` (corners of the box); the criterion takes the hull of those bounds
  (:func:`hull_pieces`), so their dependence on the pose is inside it.

Given the contract, the rest is a proof (:func:`contract_tube`): the world's plant is
linearised along the nominal lap (:mod:`.errormodel`), the deviations propagate as its
impulse response (a zonotope with one generator per tick) with every ``w_k`` taken
adversarially, the plant's linearisation remainder is bounded (the rotation by the yaw, the
only nonlinearity of the linear-tyre single-track model, and the curvature of the road's
projection), and two checks close the argument: the actuator's rate limit and the command
clip stay inactive over the whole tube, and the tube's extent lies inside every ``B_k``
(else the boxes grow and the contract is fitted again, ``rounds`` times). A check that fails
makes the verdict inconclusive.

Two numerical shortcuts remain inside the proof, both far below the bound's other terms but
not bounded: the plant's Jacobians and the CTE's gradient are central differences (their
truncation, of order 1e-8 relative, is not counted), and the remainder takes the deviations
within a tick as the larger of the tick's two ends.

The contract is the assumption: it is *evidence-backed*, not proved (a render between the
design points may break it). :func:`monitor` checks it on every tick of every lap the
falsifier drives; a lap that breaks it makes a certified verdict inconclusive. The scope is the nominal lap's
start (the centre-line start of each direction).
"""
from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..bounds import PieceSet, bound_family
from ..certification.witness import evaluate
from ..core import cache
from ..core.provenance import provenance
from ..core.verdict import CERTIFIED, INCONCLUSIVE, VIOLATED
from ..criterion.cte import CteProblem
from ..family import make_family
from ..sim.plant import Plant
from ..sim.render import render_crop
from ..sim.vehicle import cte_budget
from .cte import _condition, _condition_name
from .drive import _network
from .errormodel import closed_loop
from .falsify import FalsifyOptions, falsify
from .feedback import Feedback, _response, nominal_lap, offset_poses

#: the initial box half widths: lateral (m), heading (rad), longitudinal (m)
BOX = (0.03, math.radians(0.15), 0.10)
WORDS = "certified under the perception contract"


@dataclass(frozen=True)
class ContractOptions:
    """box: the initial half widths of ``B_k`` (e m, psi rad, l m). pool: ticks either side
    whose designs are pooled into a tick's gains (same road piece only). fresh: random
    renders per tick checked against the fit. d_poses: sample poses per tick (box corners)
    at which ``D_k`` is bounded beside the nominal one. rounds: fits of the fixed point.
    grow: a box that the tube leaves becomes ``grow`` times the tube's extent. seed: the
    fresh renders' random stream."""

    box: tuple = BOX
    pool: int = 8
    fresh: int = 8
    d_poses: int = 2
    rounds: int = 3
    grow: float = 1.5
    seed: int = 0

    def __post_init__(self):
        b = tuple(float(v) for v in self.box)
        if len(b) != 3 or not all(math.isfinite(v) and v > 0 for v in b):
            raise ValueError(f"box must be three positive half widths (e m, psi rad, l m), got {self.box!r}")
        object.__setattr__(self, "box", b)
        for name in ("pool", "fresh", "d_poses", "rounds", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "rounds" else 0):
                raise ValueError(f"{name} must be a whole number >= {1 if name == 'rounds' else 0}, got {v!r}")
        if not (math.isfinite(self.grow) and self.grow > 1):
            raise ValueError(f"grow must be a number > 1, got {self.grow!r}")

    def as_dict(self) -> dict:
        return {"box": list(self.box), "pool": self.pool, "fresh": self.fresh, "d_poses": self.d_poses,
                "rounds": self.rounds, "grow": self.grow, "seed": self.seed}


@dataclass(frozen=True)
class Contract:
    """A fitted perception contract along one nominal lap (K command ticks)."""

    direction: str
    box: np.ndarray  # (K, 3) half widths (e, psi, l)
    gains: np.ndarray  # (K, 3) per m, per rad, per m
    f0: np.ndarray  # (K,) the clear command at the nominal pose
    w: np.ndarray  # (K,) the residual the contract allows
    w_design: np.ndarray  # (K,) largest residual over the design
    w_fresh: np.ndarray  # (K,) largest residual over the fresh renders
    renders_per_tick: int
    seconds: float

    def feedback(self) -> Feedback:
        return Feedback(self.gains[:, 0], self.gains[:, 1], self.gains[:, 2], self.f0, self.w,
                        ("contract",), self.seconds)

    def evidence(self) -> dict:
        return {"renders_per_tick": self.renders_per_tick, "largest_residual": float(self.w.max()),
                "median_residual": float(np.median(self.w)),
                "largest_design_residual": float(self.w_design.max()),
                "largest_fresh_residual": float(self.w_fresh.max()),
                "box_max": {"e_m": float(self.box[:, 0].max()), "psi_deg": math.degrees(self.box[:, 1].max()),
                            "l_m": float(self.box[:, 2].max())},
                "seconds": self.seconds}


def _star(box: np.ndarray) -> np.ndarray:
    """(K, 7, 3): the nominal pose, then -+ each half width."""
    K = box.shape[0]
    out = np.zeros((K, 7, 3))
    for i in range(3):
        out[:, 1 + 2 * i, i] = -box[:, i]
        out[:, 2 + 2 * i, i] = box[:, i]
    return out


def road_pieces(route, station) -> np.ndarray:
    """The index of the road piece (straight or arc) under every station."""
    starts = np.asarray([p[0] for p in route.piece_starts], dtype=np.float64)
    return np.searchsorted(starts, np.mod(np.asarray(station, dtype=np.float64), route.length), side="right") - 1


def fit_contract(spec, net, lap, box, options: ContractOptions = ContractOptions()) -> Contract:
    """The contract along ``lap`` on the boxes ``box`` (K, 3) (see the module note)."""
    t0 = time.perf_counter()
    K = lap.K
    box = np.broadcast_to(np.asarray(box, dtype=np.float64), (K, 3)).copy()
    respond = _response(spec, net, lap.route)
    star = _star(box)
    rng = np.random.default_rng([options.seed, K, int(lap.tour_offset * 1000)])
    fresh = rng.uniform(-1.0, 1.0, size=(K, options.fresh, 3)) * box[:, None, :]
    off = np.concatenate([star, fresh], axis=1)
    S = off.shape[1]
    vals = np.asarray(respond(offset_poses(lap.pose[:K], off).reshape(-1, 3)), dtype=np.float64).reshape(K, S)
    f0 = vals[:, 0]
    dv = vals - f0[:, None]
    piece = road_pieces(lap.route, lap.station[:K])
    gains = np.empty((K, 3))
    for k in range(K):
        lo, hi = max(0, k - options.pool), min(K, k + options.pool + 1)
        j = np.arange(lo, hi)[piece[lo:hi] == piece[k]]
        X = star[j, 1:].reshape(-1, 3)
        y = dv[j, 1:7].reshape(-1)
        gains[k] = np.linalg.lstsq(X, y, rcond=None)[0]
    res = np.abs(dv - np.einsum("ksi,ki->ks", off, gains))
    w_design, w_fresh = res[:, :7].max(axis=1), (res[:, 7:].max(axis=1) if options.fresh else np.zeros(K))
    return Contract(lap.direction, box, gains, f0, np.maximum(w_design, w_fresh), w_design, w_fresh, S,
                    time.perf_counter() - t0)


def _corners(box: np.ndarray, n: int) -> np.ndarray:
    """(K, n, 3): ``n`` corners of every box, the most different first (+++, ---, +-+, ...)."""
    signs = np.array([[1, 1, 1], [-1, -1, -1], [1, -1, 1], [-1, 1, -1], [1, 1, -1], [-1, -1, 1],
                      [1, -1, -1], [-1, 1, 1]], dtype=np.float64)[:n]
    return signs[None, :, :] * box[:, None, :]


def hull_pieces(nominal: PieceSet, others: list) -> PieceSet:
    """Bounds on the deviation D = f - f0 that hold for every family of ``others`` as well
    as for ``nominal`` (all on the same uniform pieces): the nominal linear bounds moved by
    the largest amount any other's falls below (above) them on the piece, and the constant
    bounds the hull's; ``f0``, ``f1`` stay the nominal's."""
    lo_lin, hi_lin = nominal.lin_lo.copy(), nominal.lin_hi.copy()
    lo, hi = nominal.lo.copy(), nominal.hi.copy()
    f0n = nominal.f0[nominal.pose]
    for o in others:
        if o.N != nominal.N or not (np.array_equal(o.a, nominal.a) and np.array_equal(o.b, nominal.b)):
            raise ValueError("hull_pieces needs the same pieces in every family")
        f0o = o.f0[o.pose]
        for end in (nominal.a, nominal.b):
            # D's lower bound: nominal lin_lo(s) - f0n against the other's lin_lo(s) - f0o
            gap_lo = (nominal.lin_lo[:, 0] * end + nominal.lin_lo[:, 1] - f0n) - (o.lin_lo[:, 0] * end + o.lin_lo[:, 1] - f0o)
            gap_hi = (o.lin_hi[:, 0] * end + o.lin_hi[:, 1] - f0o) - (nominal.lin_hi[:, 0] * end + nominal.lin_hi[:, 1] - f0n)
            lo_lin[:, 1] = np.minimum(lo_lin[:, 1], nominal.lin_lo[:, 1] - np.maximum(gap_lo, 0.0))
            hi_lin[:, 1] = np.maximum(hi_lin[:, 1], nominal.lin_hi[:, 1] + np.maximum(gap_hi, 0.0))
        lo = np.minimum(lo, o.lo - f0o + f0n)
        hi = np.maximum(hi, o.hi - f0o + f0n)
    return replace(nominal, lo=lo, hi=hi, lin_lo=lo_lin, lin_hi=hi_lin,
                   margin=max([nominal.margin] + [o.margin for o in others]))


@dataclass(frozen=True)
class Tube:
    """The contract tube of one direction and condition, and the checks that close it."""

    direction: str
    certified_worst_m: float  # over the triangle class: any strength per pose
    model_only_m: float
    exhibited_m: float
    env: np.ndarray  # (K + 1,) the residuals' and remainders' share of the bound, m
    extent: np.ndarray  # (K, 3) the tube's half widths in (e, psi, l)
    inside: bool  # the extent lies inside every box
    rate_inactive: bool
    clip_inactive: bool
    remainder_m: float  # the plant remainder's largest share of the CTE bound
    contract: Contract
    hull: PieceSet  # the deviation bounds the criterion used (nominal and sample poses)
    rounds: int
    seconds: float
    info: dict = field(default_factory=dict)


def _responses(spec, lap, fb):
    """Impulse responses of the closed loop along ``lap`` (rows: ticks 0..K):
    ``H`` (K + 1, K) CTE per unit command deviation; ``P`` (K + 1, 3, K) the displacement
    (e, psi, l) in the nominal pose's frame; ``V`` (K + 1, 3, K) the deviation of lateral
    velocity, yaw rate and wheel angle; ``G`` (K + 1, K) the norm of CTE's response to a
    unit position disturbance at tick j (either direction); ``GP`` (K + 1, 3, K) likewise
    for the displacement and ``GV`` for (vy, r, delta)."""
    Acl, B, c = closed_loop(spec, lap, fb)
    K, n = B.shape
    yaw = lap.pose[:, 2]
    M = np.zeros((K + 1, 3, n))  # displacement (e, psi, l) as rows of the state
    M[:, 0, 0], M[:, 0, 1] = -np.sin(yaw), np.cos(yaw)
    M[:, 1, 2] = 1.0
    M[:, 2, 0], M[:, 2, 1] = np.cos(yaw), np.sin(yaw)
    H, P, V = np.zeros((K + 1, K)), np.zeros((K + 1, 3, K)), np.zeros((K + 1, 3, K))
    Gx, Gy = np.zeros((K + 1, K)), np.zeros((K + 1, K))
    GP, GV = np.zeros((K + 1, 3, K)), np.zeros((K + 1, 3, K))
    X, Y1, Y2 = np.zeros((n, K)), np.zeros((n, K)), np.zeros((n, K))
    for k in range(K):
        X, Y1, Y2 = Acl[k] @ X, Acl[k] @ Y1, Acl[k] @ Y2
        X[:, k] += B[k]
        Y1[0, k] += 1.0
        Y2[1, k] += 1.0
        H[k + 1], P[k + 1], V[k + 1] = c[k + 1] @ X, M[k + 1] @ X, X[3:6]
        Gx[k + 1], Gy[k + 1] = c[k + 1] @ Y1, c[k + 1] @ Y2
        GP[k + 1] = np.hypot(M[k + 1] @ Y1, M[k + 1] @ Y2)
        GV[k + 1] = np.hypot(Y1[3:6], Y2[3:6])
    return H, P, V, np.hypot(Gx, Gy), GP, GV


def _remainder(spec, lap, ext_psi, ext_v):
    """Per tick, a bound on the norm of the position error of the plant's linearisation over
    one tick (m), given bounds on the heading deviation ``ext_psi`` (K,) and on the lateral
    velocity and yaw rate deviations ``ext_v`` (K, 2) over the tick. The single-track model
    with linear tyres at constant speed is linear in (vy, r, delta); its one nonlinearity is
    the rotation of the rear axle's body velocity w = (v, vy - b r) by the yaw: rotating
    w0 + dw by yaw0 + dpsi instead of its linearisation errs by at most
    |dpsi|^2 |w0 + dw| / 2 + |dpsi| |dw|. Runge-Kutta's stages see yaws within dt |dr| of the
    tick's, and positions do not feed back within a step, so one tick errs by at most dt
    times the stage bound."""
    plant = Plant(spec.loop, spec.params)
    K = lap.K
    dt = spec.loop.dt
    v, b = spec.params.speed, plant.b
    dpsi = ext_psi + dt * ext_v[:, 1]
    w0 = np.hypot(v, np.abs(lap.vy[:K] - b * lap.r[:K]))
    dw = ext_v[:, 0] + b * ext_v[:, 1]
    return dt * (0.5 * dpsi ** 2 * (w0 + dw) + dpsi * dw)


def _over_tick(ext: np.ndarray) -> np.ndarray:
    """(K, ...) the larger of each tick's two ends of (K + 1, ...) extents."""
    return np.maximum(ext[:-1], ext[1:])


def _fit(spec, net, lap, box, options, parts, identity, log) -> Contract:
    """:func:`fit_contract`, kept in ``parts`` under ``identity`` and the box (the fit does not
    depend on the condition: every condition of a student shares it)."""
    if parts is None or identity is None:
        return fit_contract(spec, net, lap, box, options)
    ident = {"what": "contract", **identity, "direction": lap.direction, "options": options.as_dict(),
             "box_sha256": hashlib.sha256(np.ascontiguousarray(box, dtype=np.float64).tobytes()).hexdigest(),
             "u_sha256": hashlib.sha256(np.ascontiguousarray(lap.u, dtype=np.float64).tobytes()).hexdigest()}
    fields = ("box", "gains", "f0", "w", "w_design", "w_fresh")

    def compute():
        c = fit_contract(spec, net, lap, box, options)
        return {**{f: getattr(c, f).tolist() for f in fields}, "renders_per_tick": c.renders_per_tick,
                "seconds": c.seconds}

    def fits(rec):
        if np.asarray(rec.get("gains", [])).shape != (lap.K, 3) or not np.array_equal(np.asarray(rec["box"]), box):
            return "is not the fit of this lap and box"
        return None

    rec = cache.cached(cache.entry(parts, ident, prefix="contract-"), compute, "contract part", log, fits)
    return Contract(lap.direction, *(np.asarray(rec[f], dtype=np.float64) for f in fields),
                    int(rec["renders_per_tick"]), float(rec["seconds"]))


def contract_tube(spec, net, lap, condition, options: ContractOptions = ContractOptions(), pieces: int = 8,
                  method: str = "fast", ticks_per_pose: int = 1, clear=None, log=None, parts=None,
                  identity: dict | None = None) -> Tube:
    """The contract tube of one direction's nominal ``lap`` under ``condition`` (see the
    module note): the certified worst |CTE| over the triangle class (any strength per pose,
    held ``ticks_per_pose`` ticks), the checks that close it, and the contract behind it."""
    t0 = time.perf_counter()
    if spec.loop.vehicle_model != "dynamic":
        raise ValueError(f"the contract tube bounds the plant remainder of the dynamic (linear-tyre) vehicle, "
                         f"not {spec.loop.vehicle_model!r}")
    K = lap.K
    route = lap.route
    cond, cname = _condition(condition), _condition_name(condition)
    clear_c = _condition("clear")
    if clear is None:
        clear = render_crop(route, lap.pose[:K], clear_c, spec.crop)
    fam = make_family(clear, render_crop(route, lap.pose[:K], cond, spec.crop), cname)
    nominal = PieceSet.from_bounds(bound_family(net, fam, pieces=pieces, method=method))
    grid = np.linspace(0.0, 1.0, pieces + 1)
    f0 = nominal.f0
    dgrid = evaluate(net.forward, fam, np.broadcast_to(grid, (K, grid.size)).copy()) - f0[:, None]

    def deviations(profile):
        s = np.clip(np.asarray(profile, dtype=np.float64), 0.0, 1.0)
        return evaluate(net.forward, fam, s[:, None])[:, 0] - f0

    plant = Plant(spec.loop, spec.params)
    lp = spec.loop
    keep = 1.0 - math.exp(-plant.h / lp.actuator_tau_s) if lp.actuator_tau_s > 0 else 1.0
    cap = math.radians(lp.rate_limit_deg_s) * plant.h
    dmax_rad = spec.params.delta_max
    L = lp.latency_ticks
    applied0 = lap.queue[:K, 0] if L else lap.u
    box = np.tile(np.asarray(options.box, dtype=np.float64), (K, 1))
    R = float(route.min_radius)
    for rnd in range(1, options.rounds + 1):
        contract = _fit(spec, net, lap, box, options, parts, identity, log)
        others = []
        corners = _corners(box, options.d_poses)
        for c in range(corners.shape[1]):
            poses = offset_poses(lap.pose[:K], corners[:, c:c + 1])[:, 0]
            fc = make_family(render_crop(route, poses, clear_c, spec.crop), render_crop(route, poses, cond, spec.crop),
                             cname)
            others.append(PieceSet.from_bounds(bound_family(net, fc, pieces=pieces, method=method)))
        hull = hull_pieces(nominal, others)
        H, P, V, G, GP, GV = _responses(spec, lap, contract.feedback())
        probe = CteProblem(H, lap.cte, np.zeros(K + 1), hull, (grid, dgrid), deviations, ticks_per_pose)
        g = np.maximum(probe.up, probe.dn) + contract.w  # |d_j + omega_j| at every tick
        lin_p, lin_v = np.abs(P) @ g, np.abs(V) @ g  # (K + 1, 3)
        ext_p, ext_v, rem = lin_p, lin_v, np.zeros(K)
        for _ in range(20):  # the remainder's fixed point: increasing, a few rounds suffice
            if not (np.all(np.isfinite(ext_p)) and ext_p[:, 1].max() < 0.5):  # beyond any linearisation
                ok = False
                break
            rem = _remainder(spec, lap, _over_tick(ext_p[:, 1]) * 1.01, _over_tick(ext_v[:, :2]) * 1.01)
            new_p, new_v = lin_p + GP @ rem, lin_v + GV @ rem
            ok = np.all(new_p <= ext_p * 1.01 + 1e-15) and np.all(new_v <= ext_v * 1.01 + 1e-15)
            ext_p, ext_v = np.maximum(new_p, ext_p), np.maximum(new_v, ext_v)
            if ok:
                ext_p, ext_v = ext_p * 1.01, ext_v * 1.01  # the inflated extents the remainder assumed
                break
        else:
            ok = False
        if not ok:  # the remainder is not bounded: neither is the tube
            rem = np.full(K, np.inf)
        dpos = np.hypot(ext_p[:, 0], ext_p[:, 2])
        proj = np.where(dpos < R - np.abs(lap.cte), 0.5 * dpos ** 2 / np.maximum(R - np.abs(lap.cte) - dpos, 1e-9), np.inf)
        with np.errstate(invalid="ignore"):
            rem_cte = np.where(np.isfinite(rem).all(), G @ np.where(np.isfinite(rem), rem, 0.0), np.inf) + proj
        env = np.abs(H) @ contract.w + rem_cte
        prob = CteProblem(H, lap.cte, env, hull, (grid, dgrid), deviations, ticks_per_pose)
        tri = prob.triangle()
        inside = bool(ok and np.all(ext_p[:K] <= box))
        ext_u = np.einsum("ki,ki->k", np.abs(contract.gains), ext_p[:K]) + g
        ext_applied = np.concatenate([np.zeros(L), ext_u[: K - L]]) if L else ext_u
        # the wheel's first sub-step of a tick moves keep * (target - delta); inactive when within the cap
        rate_in = bool(np.all((np.abs(np.clip(applied0, -1, 1) * dmax_rad - lap.delta[:K])
                               + dmax_rad * ext_applied + ext_v[:K, 2]) * keep <= cap))
        clip_in = bool(np.all(np.abs(applied0) + ext_applied <= 1.0))
        if log:
            log(f"{lap.direction} {cname} round {rnd}: certified {tri.worst():.3f} m, extent e "
                f"{ext_p[:K, 0].max():.3f} m psi {math.degrees(ext_p[:K, 1].max()):.3f} deg l "
                f"{ext_p[:K, 2].max():.3f} m, inside {inside}, w max {contract.w.max():.2e}")
        if inside or rnd == options.rounds:
            break
        budget_e = float(np.max(np.abs(lap.cte))) + 2.0  # a tube wider than the road is not worth refitting
        if not np.all(np.isfinite(ext_p)) or ext_p[:K, 0].max() > budget_e or ext_p[:K, 1].max() > 0.5:
            break
        box = np.maximum(box, options.grow * ext_p[:K])
    info = {"pieces": pieces, "method": method, "box_rounds": rnd, "remainder_fixed_point": bool(ok),
            "d_max": float(np.max(np.maximum(probe.up, probe.dn))),
            "sum_abs_H_max": float(np.abs(H).sum(axis=1).max()),
            "w_share_max_m": float((np.abs(H) @ contract.w).max()),
            "exhibited_side": tri.worse_side("exhibited")}
    return Tube(lap.direction, tri.worst(), tri.worst("model"), tri.worst("exhibited"), env, ext_p[:K], inside,
                rate_in, clip_in, float(rem_cte.max()), contract, hull, rnd, time.perf_counter() - t0, info)


def displacement(nominal_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(T, 3) the (e, psi, l) of ``pose`` (T, 3) from ``nominal_pose`` (T, 3) in the nominal
    pose's own frame (the contract's coordinates)."""
    d = pose[:, :2] - nominal_pose[:, :2]
    c, s = np.cos(nominal_pose[:, 2]), np.sin(nominal_pose[:, 2])
    dpsi = np.mod(pose[:, 2] - nominal_pose[:, 2] + math.pi, 2 * math.pi) - math.pi
    return np.column_stack([-s * d[:, 0] + c * d[:, 1], dpsi, c * d[:, 0] + s * d[:, 1]])


def _band_at(hull: PieceSet, k: int, s: np.ndarray) -> tuple:
    """(lo, hi): the hull's bounds on D_k at strengths ``s`` (any number) at tick k."""
    first = int(np.searchsorted(hull.pose, k, side="left"))
    last = int(np.searchsorted(hull.pose, k, side="right")) - 1
    j = np.minimum(first + np.searchsorted(hull.b[first:last + 1], s, side="left"), last)
    f0 = hull.f0[k]
    lo = np.maximum(hull.lo[j], hull.lin_lo[j, 0] * s + hull.lin_lo[j, 1]) - f0
    hi = np.minimum(hull.hi[j], hull.lin_hi[j, 0] * s + hull.lin_hi[j, 1]) - f0
    return lo, hi


def deviation_band(hull: PieceSet, s: np.ndarray) -> tuple:
    """(lo, hi) (P,): the hull's bounds on D_k(s_k) at one strength per tick."""
    s = np.asarray(s, dtype=np.float64)
    out = np.array([[v[0] for v in _band_at(hull, k, s[k:k + 1])] for k in range(hull.P)])
    return out[:, 0], out[:, 1]


def monitor(tube: "Tube", lap):
    """A falsifier monitor (:func:`.falsify.falsify`): at tick k, the rows whose pose leaves
    ``B_k`` or whose command leaves the contract's band; every tick past the nominal lap's
    last is flagged too (the contract says nothing there)."""
    c = tube.contract

    def check(k, poses, u, s):
        if k >= lap.K:
            return np.ones(len(u), dtype=bool)
        dp = displacement(np.broadcast_to(lap.pose[k], poses.shape), poses)
        out_box = np.any(np.abs(dp) > c.box[k], axis=1)
        lo, hi = _band_at(tube.hull, k, np.asarray(s, dtype=np.float64))
        r = np.asarray(u, dtype=np.float64) - c.f0[k] - dp @ c.gains[k]
        return out_box | (r < lo - c.w[k]) | (r > hi + c.w[k])

    return check


def verdict_of(tube: "Tube", budget: float, leaves_lane: bool, violations: int) -> tuple:
    """(verdict, why) of one direction: violated on a driven lap out of the lane; else
    inconclusive when the tube is not closed or a driven tick broke the contract; else
    certified (under the perception contract) when the bound is within the budget."""
    if leaves_lane:
        return VIOLATED, "a driven lap leaves the lane"
    if not tube.inside:
        return INCONCLUSIVE, "the tube leaves its boxes (the contract does not cover it)"
    if not tube.rate_inactive or not tube.clip_inactive:
        return INCONCLUSIVE, "the actuator's rate limit or the command clip may act inside the tube"
    if violations:
        return INCONCLUSIVE, f"the contract is broken on {violations} driven ticks"
    if tube.certified_worst_m <= budget:
        return CERTIFIED, WORDS
    return INCONCLUSIVE, "the certified bound exceeds the budget"


def contract_case(built, student, condition, options: ContractOptions = ContractOptions(), pieces: int = 8,
                  method: str = "fast", falsify_options: FalsifyOptions | None = FalsifyOptions(beam=2),
                  log=None, parts=None) -> dict:
    """The contract tube of every direction of the study's tour, the falsifier's worst lap of
    the triangle class from the same start (the nominal lap's), and every tick of every
    partial lap it drove checked against the contract (JSON-ready, with provenance)."""
    t0 = time.perf_counter()
    spec = built.config.spec
    name, net = _network(built, student)
    budget = cte_budget(params=spec.params)
    cond = _condition(condition)
    out = []
    for k, direction in enumerate(spec.tour.directions):
        lap = nominal_lap(spec, net, k)
        tube = contract_tube(spec, net, lap, cond, options, pieces, method, spec.capture_every, log=log, parts=parts,
                             identity={"study": built.config.name, "digest": (built.manifest or {}).get("digest"),
                                       "student": (built.manifest or {}).get("files", {}).get(f"{name}.pt"),
                                       "loop": spec.loop.as_dict()})
        d = {"direction": direction, "ticks": lap.K, "certified_worst_cte_m": tube.certified_worst_m,
             "model_only_m": tube.model_only_m, "exhibited_worst_cte_m": tube.exhibited_m,
             "remainder_m": tube.remainder_m, "inside_boxes": tube.inside, "rate_limit_inactive": tube.rate_inactive,
             "clip_inactive": tube.clip_inactive, "box_rounds": tube.rounds,
             "extent_max": {"e_m": float(tube.extent[:, 0].max()), "psi_deg": math.degrees(tube.extent[:, 1].max()),
                            "l_m": float(tube.extent[:, 2].max())},
             "evidence": tube.contract.evidence(), "seconds": tube.seconds, **tube.info}
        leaves, flagged = False, 0
        if falsify_options is not None:
            laps = {}
            for cls in ("circle", "triangle"):
                f = falsify(spec, net, lap.route, cond, cls, lap.pose[0], falsify_options, monitor=monitor(tube, lap))
                laps[cls] = {"worst_cte_m": f.worst_cte_m, "leaves_lane": f.leaves_lane,
                             "fail_step": f.fail_step, "steps": f.steps, "monitored": f.monitored,
                             "s": [float(v) for v in f.s], "station_m": [float(v) for v in f.station]}
                leaves |= f.leaves_lane
                flagged += f.monitored["flagged"]
            d["driven"] = laps
            d["contract_violations"] = flagged
        v, why = verdict_of(tube, budget, leaves, flagged)
        d["verdict"], d["why"] = v, why
        if log:
            log(f"{direction}: {v} ({why}); certified {tube.certified_worst_m:.3f} m")
        out.append(d)
    order = {VIOLATED: 0, INCONCLUSIVE: 1, CERTIFIED: 2}
    worst = min(out, key=lambda d: order[d["verdict"]])
    files = (built.manifest or {}).get("files", {})
    cond_fields = {k: v for k, v in vars(cond).items() if isinstance(v, (int, float, str, bool))}
    return {"what": "the lane certificate under a perception contract (see sensopt.closedloop.contract)",
            "study": built.config.name, "student": name, "condition": type(cond).__name__.lower(),
            "condition_parameters": cond_fields, "budget_m": float(budget),
            "verdict": worst["verdict"], "words": WORDS if worst["verdict"] == CERTIFIED else worst["why"],
            "assumes": "the perception contract (fitted on renders: evidence, not proof); the plant and the "
                       "deviation bounds are proved given it",
            "directions": out, "seconds": time.perf_counter() - t0,
            "provenance": provenance(
                inputs={"study": {"name": built.config.name, "digest": (built.manifest or {}).get("digest")},
                        "student": {"name": name, "sha256": files.get(f"{name}.pt")}},
                parameters={"contract": options.as_dict(), "pieces": pieces, "method": method,
                            "falsify": None if falsify_options is None else
                            {"beam": falsify_options.beam, "levels": list(falsify_options.levels),
                             "every": falsify_options.every or spec.capture_every},
                            "condition": cond_fields, "budget_m": float(budget), "loop": spec.loop.as_dict(),
                            "route": spec.route, "class": "triangle"})}


__all__ = ["BOX", "WORDS", "Contract", "ContractOptions", "Tube", "contract_case", "contract_tube",
           "deviation_band", "displacement", "fit_contract", "hull_pieces", "monitor", "road_pieces", "verdict_of"]
