"""One case (network x condition) through the whole chain.

family -> per-pose bounds -> criterion (certified) -> witness search and replay
(exhibited) -> branch and bound until the gap closes -> verdict, for every profile class,
under one :class:`~sensopt.certification.spec.CaseSpec`. :class:`CaseResult` holds what the
computation made (the outcomes with their witnesses as arrays, the initial and the refined
pieces); :meth:`CaseResult.record` is its result record, as a certificate stores it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..bounds import PieceSet, PiecewiseBounds, PreparedNetwork, SegmentBounder, bound_family
from ..bounds.exact import as_upper, line_restriction, not_piecewise_linear
from ..bounds.methods import refine_method
from ..core import timing
from ..core.params import ParameterError
from ..core.verdict import SoundnessError, decide
from ..criterion.profile import ProfileClass, maximise
from ..family import Family
from ..network.model import Network
from ..results.checks import FrozenMap
from ..results.records import CaseRecord, ClassOutcome
from ..solvers import SolverError
from .branch import Budget, Refinement, window_mean
from .spec import CaseSpec
from .witness import search

#: the fields of a class record, in the order a certificate writes them
CLASS_KEYS = ("certified", "exhibited", "certified_rel", "exhibited_rel", "gap", "gap_rel", "verdict",
              "vnncomp_status", "exact", "description", "status", "initial_certified", "initial_certified_rel",
              "window", "solver", "solver_status", "iterations", "pieces", "seconds", "witness_lo", "witness_hi",
              "cross_checks", "s_star", "s_star_lo", "s_star_hi")


@dataclass(frozen=True)
class Outcome:
    """Certified and exhibited extremes of the road (or window) averaged deviation over one
    profile class, with how they were reached."""

    profile_class: str
    cert_lo: float
    cert_hi: float
    exh_lo: float
    exh_hi: float
    witness_lo: np.ndarray  # (P,) the profile that exhibits exh_lo
    witness_hi: np.ndarray
    verdict: str
    exact: bool = False
    status: tuple = ("converged", "converged")  # lo side, hi side: converged/budget/stalled/not refined
    initial: tuple = (np.nan, np.nan)  # certified (lo, hi) on the initial uniform pieces
    window: tuple = (None, None)  # (start, stop) of the worst window per side (windowed classes)
    solver: str = ""
    solver_status: tuple = ("", "")
    iterations: tuple = (0, 0)
    seconds: float = 0.0
    pieces: int = 0  # pieces in the record when this class was last solved
    description: str = ""
    checks: dict = field(default_factory=dict)  # cross-checks by other back ends

    @property
    def gap(self) -> float:
        """Largest distance between what is proved and what is shown, either side."""
        return max(self.cert_hi - self.exh_hi, self.exh_lo - self.cert_lo)

    def worst(self, which: str = "cert") -> float:
        """The signed extreme of larger magnitude (``cert`` or ``exh``)."""
        lo, hi = getattr(self, which + "_lo"), getattr(self, which + "_hi")
        return hi if abs(hi) >= abs(lo) else lo

    def s_star(self) -> float | None:
        """The common strength of the worst exhibited side (square only)."""
        if self.profile_class != "square":
            return None
        w = self.witness_hi if abs(self.exh_hi) >= abs(self.exh_lo) else self.witness_lo
        return float(w[0])

    def record(self, tol: float) -> ClassOutcome:
        """This class's result record (its ``_rel`` fields over ``tol``; witnesses rounded to
        12 decimals, the square's s* from the unrounded witness)."""
        square = self.profile_class == "square"
        other = {  # certified_rel, exhibited_rel, gap_rel: the record's own, over its tol
            "exact": bool(self.exact),
            "initial_certified": [float(self.initial[0]), float(self.initial[1])],
            "initial_certified_rel": [float(self.initial[0] / tol), float(self.initial[1] / tol)],
            "window": [None if w is None else list(w) for w in self.window],
            "solver": self.solver,
            "solver_status": list(self.solver_status),
            "iterations": list(self.iterations),
            "pieces": int(self.pieces),
            "seconds": float(self.seconds),
        }
        if self.checks:
            other["cross_checks"] = self.checks
        if square:
            other["s_star_lo"], other["s_star_hi"] = float(self.witness_lo[0]), float(self.witness_hi[0])
        return ClassOutcome(
            self.profile_class, (float(self.cert_lo), float(self.cert_hi)), (float(self.exh_lo), float(self.exh_hi)),
            self.verdict, tuple(round(float(v), 12) for v in self.witness_lo),
            tuple(round(float(v), 12) for v in self.witness_hi), self.s_star() if square else None,
            tuple(self.status), self.description, FrozenMap(other), CLASS_KEYS, float(tol))


@dataclass(frozen=True)
class CaseResult:
    model: str
    condition: str
    tol: float
    vacuous: bool
    outcomes: dict  # profile class name -> Outcome
    bounds: PiecewiseBounds  # the initial uniform pieces
    timings: dict = field(default_factory=dict)
    evaluations: int = 0
    pieces: PieceSet | None = None  # the refined pieces at the end
    refine_method: str | None = None  # what the split pieces' children were bounded with
    budget: Budget | None = None
    exact: dict | None = None  # region counts of the exact line restriction, when computed

    @property
    def verdict(self) -> str:
        """The case verdict is the seed paper's criterion: a free strength per pose."""
        return self.outcomes["triangle"].verdict

    def record(self) -> CaseRecord:
        """The case's result record (:class:`~sensopt.results.records.CaseRecord`): every
        class's outcome, the bounds' statistics, the gap target, timings and evaluations."""
        tol, pb, refined = self.tol, self.bounds, self.pieces
        width = pb.hi - pb.lo
        other = {
            "bounds": {
                "method": pb.method,
                "pieces": int(pb.pieces),
                "margin": float(pb.margin),
                "piece_width_median": float(np.median(width)),
                "piece_width_max": float(width.max()),
                "unstable_per_layer": pb.stats.get("unstable", []),
                "backward_rows_per_layer": pb.stats.get("backward_rows", []),
                "removed_units": pb.stats.get("removed_units", 0),
                "simplify_error": float(pb.stats.get("simplify_error", 0.0)),
                "refine_method": self.refine_method or pb.method,
                "refined_pieces": int(refined.N) if refined is not None else int(pb.P * pb.pieces),
                "refined_pieces_per_pose_max": int(refined.counts().max()) if refined is not None else int(pb.pieces),
                "refined_width_min": float((refined.b - refined.a).min()) if refined is not None else float((pb.b - pb.a).min()),
            },
            "exact_restriction": self.exact,
            "gap_target": float(self.budget.gap) if self.budget is not None else None,
            "gap_target_rel": float(self.budget.gap / tol) if self.budget is not None else None,
            "timings": {k: _plain(v) if isinstance(v, dict) else float(v) for k, v in self.timings.items()},
            "network_evaluations": int(self.evaluations),
        }
        return CaseRecord(self.model, self.condition, self.verdict, bool(self.vacuous), float(tol),
                          FrozenMap((name, o.record(tol)) for name, o in self.outcomes.items()),
                          int(pb.P), FrozenMap(other))


def _plain(v):
    """A timing as JSON holds it: numbers as floats (counts and calls as ints), mappings
    (the stages) member by member."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return int(v) if isinstance(v, int) and not isinstance(v, bool) else float(v)


def _order(classes):
    """Solve order: the free class first (it refines every pose), then one strength, then
    the rest; windowed classes after the whole-route ones."""
    rank = {"circle": 0, "free": 1, "single": 2}
    return sorted(classes, key=lambda c: (c.window is not None, rank.get(c.kind, 3)))


def certify_case(network: Network, family: Family, spec: CaseSpec, *, prepared: PreparedNetwork | None = None,
                 progress: bool = False, blocks=None) -> CaseResult:
    """One case through the chain under ``spec`` (a :class:`~sensopt.certification.spec.CaseSpec`,
    resolved once from the options): bounds on uniform pieces, then for every profile class
    branch and bound until certified and exhibited values are within ``spec.budget.gap``.

    ``prepared``: the network's prepared form, when the caller has it. ``progress``: bars on
    stderr. ``blocks``: the uniform pieces' bounds computed elsewhere, pose block by pose
    block (``bound_family``'s blocks; a cluster's workers): the same numbers, assembled here.
    The spec's ``check`` back ends run on the final pieces as cross-checks; ``exact`` also
    computes the exact line restriction of the network along every segment and replays each
    class's exact optimum on it as a witness (costly on real networks: hundreds of linear
    regions per pose), reporting its region counts; ``search_grid`` also seeds the
    witnesses with a grid search (always done without refinement, where the replayed
    maximisers of one round are all there is).

    ``timings`` holds the seconds of the case's steps (``bounds_s``, ``witness_s``,
    ``refine_s``, ``bounder_s``) and ``stages``: this case's :mod:`sensopt.core.timing`
    stages (seconds, calls, the split's pieces; ``other`` the rest of the three steps).
    """
    with timing.stage_times() as st:
        case = _certify_case(network, family, spec, prepared, progress, blocks)
    t = case.timings
    stages = st.summary(sum(t[k] for k in ("bounds_s", "witness_s", "refine_s")))
    return replace(case, timings={**t, "stages": stages})


def _certify_case(network, family, spec, prepared, progress, blocks) -> CaseResult:
    if not isinstance(spec, CaseSpec):
        raise ParameterError(f"certify_case takes a CaseSpec (CaseSpec.of(options, poses)), got {type(spec).__name__}")
    tol, classes, budget, solver = spec.tol, list(spec.classes), spec.budget, spec.solver
    method, batch, pieces, check = spec.method, spec.batch, spec.pieces, spec.check
    prep = prepared or PreparedNetwork.of(network)
    why = not_piecewise_linear(prep.compiled, prep.maps) if spec.exact else None
    if why:  # before any bound is computed
        raise ParameterError(f"--exact (the exact line restriction) is for piecewise-linear networks; "
                             f"{network.name or 'this network'}: {why}")
    t0 = time.perf_counter()
    bounder = SegmentBounder(network, family, method, batch, prep)
    pb = bound_family(network, family, pieces, method, progress=progress, bounder=bounder, blocks=blocks)
    t1 = time.perf_counter()
    edges = np.concatenate([pb.a[0], pb.b[0, -1:]])
    calls = [0]

    def fast(x):
        # search on the simplified network in float32: it only proposes profiles, every
        # reported value is a float64 replay on the original network
        calls[0] += x.shape[0]
        return prep.search_forward(x.to(device=prep.compiled.device, dtype=torch.float32)).double()

    P = family.P
    # a split piece's children are bounded by the refinement's method (crown's: fast), each
    # keeping whatever of its parent's bound is tighter
    children = bounder.sibling(refine_method(method))
    ref = Refinement(network, family, children, PieceSet.from_bounds(pb), budget, solver)
    ref.progress = progress
    ref.exhibit(np.zeros(P))
    ref.exhibit(np.ones(P))
    # with branch and bound the witnesses come from replaying each round's maximiser, which
    # converges on the optimum; the grid search only seeds the paper's one-shot method
    if not family.vacuous and (not budget.refine or spec.search_grid):
        found = search(fast, family, pb.f0, edges)
        for prof in (found.free_hi, found.free_lo, np.full(P, found.common_hi),
                     np.full(P, found.common_lo)):
            ref.exhibit(prof)
    exact_stats = None
    if spec.exact and not family.vacuous:
        exact_stats = _exact_witnesses(network, family, classes, ref)
    t2 = time.perf_counter()
    timing.mark("refine")
    initial = {}
    for cls in classes:
        if cls.kind != "circle":
            initial[cls] = tuple(s * maximise(ref.pieces.upper(s), cls, solver).value
                                 for s in (-1.0, 1.0))
    sides = {}
    for cls in _order(classes):
        if cls.kind == "circle":
            continue
        sides[cls] = {s: ref.run(cls, s) for s in (-1.0, 1.0)}
    outcomes = {}
    for cls in classes:
        t_cls = time.perf_counter()
        if cls.kind == "circle":
            outcomes[cls.name] = _circle(cls, ref, tol)
            continue
        lo, hi = (ref.recheck(cls, s, sides[cls][s]) for s in (-1.0, 1.0))
        timed_out = "budget" in (lo.status, hi.status)
        checks = _cross_check(ref, cls, lo, hi, check) if check and cls.window is None else {}
        outcomes[cls.name] = Outcome(
            cls.name, lo.cert, hi.cert, lo.exh, hi.exh, lo.witness, hi.witness,
            decide(lo.cert, hi.cert, lo.exh, hi.exh, tol, timed_out),
            status=(lo.status, hi.status), initial=initial[cls], window=(lo.window, hi.window),
            solver=hi.solver, solver_status=(lo.solver_status, hi.solver_status),
            iterations=(lo.iterations, hi.iterations),
            seconds=lo.seconds + hi.seconds + time.perf_counter() - t_cls,
            pieces=ref.pieces.N, description=cls.describe(), checks=checks)
    t3 = time.perf_counter()
    return CaseResult(
        model=network.name, condition=family.condition, tol=tol, vacuous=family.vacuous,
        outcomes=outcomes, bounds=pb,
        timings={"bounds_s": t1 - t0, "witness_s": t2 - t1, "refine_s": t3 - t2,
                 "bounder_s": bounder.seconds + (children.seconds if children is not bounder else 0.0),
                 **({"bounds_blocks": len(blocks)} if blocks is not None else {})},
        evaluations=calls[0] + sum(r.profile.size for r in ref.replays.values()),
        pieces=ref.pieces, budget=budget, exact=exact_stats, refine_method=children.method,
    )


def _exact_witnesses(network, family, classes, ref: Refinement) -> dict:
    """Each class's optimum on the exact piecewise-linear D_p, replayed as a witness."""
    t0 = time.perf_counter()
    lr = line_restriction(network, family)
    for cls in classes:
        if cls.kind == "circle":
            continue
        for s in (-1.0, 1.0):
            m = maximise(as_upper(lr, s), cls, "dp")
            ref.exhibit(ref._member(cls, m))
    rc = lr.region_counts()
    return {"regions_total": int(rc.sum()), "regions_median": float(np.median(rc)),
            "regions_max": int(rc.max()), "seconds": time.perf_counter() - t0}


def _circle(cls: ProfileClass, ref: Refinement, tol: float) -> Outcome:
    """s = 1 everywhere: the forward value itself, widened by the engine's margin."""
    pieces = ref.pieces
    dev = pieces.f1 - pieces.f0
    r = ref.exhibit(np.ones(pieces.P))
    W = cls.window
    out = {}
    for s in (-1.0, 1.0):
        v, st = window_mean(s * dev, W)
        e, st_e = window_mean(s * r.deviations, W)
        out[s] = (s * (v + pieces.margin), s * e, None if W is None else (st_e, st_e + W))
    (clo, elo, wlo), (chi, ehi, whi) = out[-1.0], out[1.0]
    ones = np.ones(pieces.P)
    return Outcome(cls.name, clo, chi, elo, ehi, ones, ones, decide(clo, chi, elo, ehi, tol),
                   exact=True, initial=(clo, chi), window=(wlo, whi), solver="forward pass",
                   solver_status=("exact", "exact"), pieces=pieces.N,
                   description=cls.describe())


def _cross_check(ref: Refinement, cls: ProfileClass, lo, hi, solvers_, time_limit=120.0) -> dict:
    """Solve the final pieces' criterion with other back ends. Their dual bound must not be
    below the exact programme's value, nor their incumbent (a feasible profile's value)
    above it, beyond the back ends' tolerance: either would be an error, not a result."""
    out = {}
    for name in solvers_:
        res = {}
        for s, side in ((-1.0, lo), (1.0, hi)):
            g = ref.pieces.upper(s)
            try:
                m = maximise(g, cls, name, time_limit=time_limit)
            except SolverError as exc:  # the back end gave no answer: say so, check nothing
                res["hi" if s > 0 else "lo"] = {"status": "error", "message": str(exc)}
                continue
            exact = maximise(g, cls, "dp").value
            pad = float(m.info.get("pad", 0.0)) / g.P + 1e-9
            incumbent = m.info.get("incumbent")
            incumbent = None if incumbent is None else float(incumbent) / g.P
            if m.value < exact - pad or (incumbent is not None and not m.info.get("relaxed")
                                         and incumbent > exact + pad):
                raise SoundnessError(f"{name} and the exact programme disagree on {cls.name}: "
                                     f"bound {m.value:.12g}, incumbent {incumbent}, exact {exact:.12g}")
            res["hi" if s > 0 else "lo"] = {"bound": s * m.value, "incumbent": None if incumbent is None else s * incumbent,
                                            "exact": s * exact, "status": m.status,
                                            "seconds": m.seconds, "relaxed": bool(m.info.get("relaxed"))}
        out[name] = res
    return out


__all__ = ["CLASS_KEYS", "CaseResult", "Outcome", "certify_case"]
