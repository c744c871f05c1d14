"""One case (network x condition) through the whole chain, and a study of cases.

family -> per-pose bounds -> criterion (certified) -> witness search and replay
(exhibited) -> branch and bound until the gap closes -> verdict, for every profile class.
"""
from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..bounds import PieceSet, PiecewiseBounds, PreparedNetwork, SegmentBounder, bound_family
from ..bounds.margin import MARGIN_RULE
from .branch import Budget, Refinement, window_mean
from ..criterion.profile import ProfileClass, maximise, parse_profile, parse_profiles
from ..family import Family, ends, make_family, require_finite_float32, require_frames_match
from ..network.model import Network
from .options import CertifyOptions
from ..core import params, timing
from ..core.provenance import provenance
from ..results.records import CaseRecord, ResultError
from ..vehicle.inputs import ToleranceError, linear_tolerance, window_poses
from ..core.verdict import SoundnessError, decide
from ..solvers import SolverError
from .witness import search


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
    budget: Budget | None = None
    exact: dict | None = None  # region counts of the exact line restriction, when computed

    @property
    def verdict(self) -> str:
        """The case verdict is the seed paper's criterion: a free strength per pose."""
        return self.outcomes["triangle"].verdict


def default_budget(tol: float, gap_rel: float = 1e-3, **kw) -> Budget:
    return Budget(gap=gap_rel * tol, **kw)


def _order(classes):
    """Solve order: the free class first (it refines every pose), then one strength, then
    the rest; windowed classes after the whole-route ones."""
    rank = {"circle": 0, "free": 1, "single": 2}
    return sorted(classes, key=lambda c: (c.window is not None, rank.get(c.kind, 3)))


def certify_case(network: Network, family: Family, tol: float, pieces=16,
                 method: str = "crown", prepared: PreparedNetwork | None = None,
                 progress: bool = False, batch: int | None = None, profiles=None,
                 budget: Budget | None = None, solver: str = "dp", check=(),
                 window: int | None = None, exact: bool = False,
                 search_grid: bool = False, blocks=None) -> CaseResult:
    """One case through the chain: bounds on uniform pieces, then for every profile class
    branch and bound until certified and exhibited values are within ``budget.gap``.

    ``profiles``: profile classes (objects or spec strings; default circle, square,
    triangle). ``window``: also solve every class windowed over this many poses.
    ``check``: other criterion back ends run on the final pieces as cross-checks.
    ``exact``: also compute the exact line restriction of the network along every segment
    and replay each class's exact optimum on it as a witness (costly on real networks:
    hundreds of linear regions per pose); its region counts are reported.
    ``search_grid``: also seed the witnesses with a grid search (always done without
    refinement, where the replayed maximisers of one round are all there is).
    ``blocks``: the uniform pieces' bounds computed elsewhere, pose block by pose block
    (``bound_family``'s blocks; a cluster's workers): the same numbers, assembled here.
    """
    classes = [parse_profile(c) if isinstance(c, str) else c
               for c in (profiles or ["circle", "square", "triangle"])]
    for need in ("circle", "square", "triangle"):  # the paper's three are always reported
        if parse_profile(need) not in classes:
            classes.append(parse_profile(need))
    if window is not None:
        W = min(int(window), family.P)
        classes += [c.windowed(W) for c in list(classes) if c.window is None]
    classes = [c if c.window is None or c.window < family.P else c.base for c in classes]
    classes = list(dict.fromkeys(classes))
    budget = budget or default_budget(tol)
    prep = prepared or PreparedNetwork.of(network)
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
        return prep.search.forward(x.to(device=prep.compiled.device, dtype=torch.float32)).double()

    P = family.P
    ref = Refinement(network, family, bounder, PieceSet.from_bounds(pb), budget, solver)
    ref.progress = progress
    ref.exhibit(np.zeros(P))
    ref.exhibit(np.ones(P))
    # with branch and bound the witnesses come from replaying each round's maximiser, which
    # converges on the optimum; the grid search only seeds the paper's one-shot method
    if not family.vacuous and (not budget.refine or search_grid):
        found = search(fast, family, pb.f0, edges)
        for prof in (found.free_hi, found.free_lo, np.full(P, found.common_hi),
                     np.full(P, found.common_lo)):
            ref.exhibit(prof)
    exact_stats = None
    if exact and not family.vacuous:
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
                 "bounder_s": bounder.seconds,
                 **({"bounds_blocks": len(blocks)} if blocks is not None else {})},
        evaluations=calls[0] + sum(r.profile.size for r in ref.replays.values()),
        pieces=ref.pieces, budget=budget, exact=exact_stats,
    )


def _exact_witnesses(network, family, classes, ref: Refinement) -> dict:
    """Each class's optimum on the exact piecewise-linear D_p, replayed as a witness."""
    from ..bounds.exact import as_upper, line_restriction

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


#: the entry of a resume part that records what its case was computed from
PART = "part_of"


def _case_identity(parameters: dict, inputs: dict, condition: str) -> dict:
    """What a case is computed from, by content: the inputs' hashes (model, captures,
    preprocess), every verdict-changing parameter and the condition, not where the files
    lie; as plain JSON (what a resume part records and is compared with)."""
    content = {k: {f: v for f, v in (d.items() if isinstance(d, dict) else [("value", d)])
                   if f not in ("path", "source", "config")}
               for k, d in inputs.items()}
    # how, not what: the workers, the scheduler, and the options record (its verdict-changing fields are
    # in the parameters already; device and batch change only the rounding, inside the margin)
    parameters = {k: v for k, v in parameters.items() if k not in ("workers", "scheduler", "options")}
    return json.loads(json.dumps({"parameters": parameters, "inputs": content, "condition": condition},
                                 sort_keys=True, default=str))


def _case_key(parameters: dict, inputs: dict, condition: str) -> str:
    """Identifies a case by content (:func:`_case_identity`): its resume part's file name."""
    blob = json.dumps(_case_identity(parameters, inputs, condition), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _first_difference(got, want, at: str = "") -> str:
    """The first field (dotted path) where two plain JSON records differ."""
    if isinstance(got, dict) and isinstance(want, dict):
        for k in sorted(set(got) | set(want), key=str):
            if k not in got or k not in want or got[k] != want[k]:
                return _first_difference(got.get(k), want.get(k), f"{at}.{k}" if at else str(k))
    return at or "the record"


@dataclass
class _Plan:
    """One model's run of a study: its parameters and inputs, the cases resumed, the cases
    still to certify ((name, part) pairs) and what certifying one needs."""

    names: list
    parameters: dict
    inputs: dict
    tol: float
    net: Network
    prep: PreparedNetwork
    case_kw: dict
    caps: object
    dev: torch.device
    cases: dict = field(default_factory=dict)
    pending: list = field(default_factory=list)
    keys: dict = field(default_factory=dict)  # name -> content key of the case
    identities: dict = field(default_factory=dict)  # name -> what the case is computed from


def certify_study(network: Network, captures, options: CertifyOptions | None = None, *,
                  conditions=None, inputs: dict | None = None, checkpoint=None,
                  include_clear: bool = True, log=None, progress: bool = False) -> dict:
    """Certify every condition of a capture set under ``options`` (a
    :class:`~sensopt.certification.options.CertifyOptions`, default its defaults); returns the JSON-ready
    study record.

    ``conditions``: the condition names (default all, plus the vacuous clear row when
    ``include_clear``). ``inputs``: provenance of the inputs (hashes), recorded with the
    parameters. With ``checkpoint`` (a folder), every finished case is saved there at once
    and a rerun with the same inputs and parameters takes it from there instead of
    recomputing it. ``log``: a function of one message line; ``progress``: bars on stderr.

    ``options.workers`` > 1 certifies the conditions in that many processes of one thread
    each (on CPU): the bound engine is bound by memory traffic, and one-thread processes
    side by side do more work than one process with many threads. ``options.scheduler``
    runs them on a dask.distributed cluster instead (docs/scale.md). A case certified in a
    worker is the same case, bit for bit, as in a one-thread process (unless its time limit
    stops it); the record says how it ran (``workers``, ``scheduler``).
    """
    return certify_models([(network, inputs)], captures, options, conditions=conditions,
                          checkpoint=checkpoint, include_clear=include_clear, log=log,
                          progress=progress)


def certify_models(models, captures, options: CertifyOptions | None = None, *, conditions=None,
                   checkpoint=None, include_clear: bool = True, log=None,
                   progress: bool = False) -> dict:
    """Certify several networks on one capture set (a seed sweep): ``models`` is a list of
    ``(network, inputs)``, each as :func:`certify_study` takes them. Every (model, condition)
    case is one task for the workers or the cluster, all of them side by side; the result
    is one study record of every model's cases, in the order given, with
    ``provenance.inputs.models`` listing each model's inputs (one model: as certify_study)."""
    from ..core import params

    o = options if options is not None else CertifyOptions()
    if not isinstance(o, CertifyOptions):
        raise params.ParameterError(f"options must be a CertifyOptions, got {type(o).__name__}")
    models = list(models)
    if not models:
        raise params.ParameterError("models: the list is empty")
    if o.scheduler is not None:  # before any work: dask missing is a one-line error now
        from .cluster import require_dask

        require_dask()
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt:
        ckpt.mkdir(parents=True, exist_ok=True)
    plans = [_plan(network, captures, o, conditions, inputs, ckpt, include_clear, log)
             for network, inputs in models]
    names = [p.net.name for p in plans]
    if len(set(names)) < len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise params.ParameterError(f"models: two models are named {dup[0]!r}; every model needs its own name")
    _run(plans, o, log, progress)
    runs = [_payload(p) for p in plans]
    if len(runs) == 1:
        return runs[0]
    from ..results.records import stamp

    prov = runs[0]["provenance"]  # the parameters are the same for every model but one:
    # the a-priori margin is the network's own, so each model's entry records its own
    prov["inputs"]["models"] = [
        {**r["provenance"]["inputs"].get("model", r["provenance"]["inputs"]["network"]),
         "margin_a_priori": r["provenance"]["parameters"]["margin_a_priori"]} for r in runs]
    prov["parameters"]["margin_a_priori"] = max(m["margin_a_priori"] for m in prov["inputs"]["models"])
    prov["inputs"].pop("model", None)
    prov["inputs"].pop("network", None)
    return stamp({"what": runs[0]["what"], "notes": runs[0]["notes"], "tol": runs[0]["tol"],
                  "cases": [c for r in runs for c in r["cases"]], "provenance": prov})


def _plan(network, captures, o: CertifyOptions, conditions, inputs, ckpt, include_clear, log) -> _Plan:
    from ..core import params

    tol_inputs = o.tolerance
    tol = linear_tolerance(tol_inputs)
    names = list(captures.condition_names) if conditions is None else list(conditions)
    if not names:
        raise params.ParameterError("conditions: the list is empty (name at least one condition, "
                                    "or leave it out for all of them)")
    if include_clear and conditions is None:
        names = ["clear"] + names
    wanted = [n for n in names if n != "clear"]
    stride, gap, workers, method, solver, check = o.stride, o.gap, o.workers, o.method, o.solver, o.check_solvers
    caps = captures.select(stride=stride, conditions=wanted or None)
    pieces = params.pieces(o.pieces, caps.P)
    if o.max_pieces is not None:  # what branch and bound may grow a case to, checked as pieces are
        params.require_memory(f"max_pieces {o.max_pieces}", float(o.max_pieces) * params.BYTES_PER_PIECE)
    # the family's ends in float32, as the network runs: NaN or inf there is refused now
    require_frames_match(caps.frame_shape, network)
    require_finite_float32(network, ends(caps))
    dev = torch.device(params.device(o.device))
    if o.scheduler is not None and dev.type != "cpu":
        raise params.ParameterError(f"scheduler: the cluster's workers certify on their CPUs; "
                                    f"device {o.device} is for an in-process run")
    net = network.to(device=dev)
    prep = PreparedNetwork.of(net)
    batch = params.batch(o.batch, max(b.size for b in prep.compiled.blocks))
    if batch is None:  # the engine's own choice, resolved here: the cluster's pose blocks follow it
        from ..bounds.piecewise import auto_batch

        batch = auto_batch(prep.compiled)
    classes = parse_profiles(",".join(o.profiles))
    W, window_note = _window(o.window, caps, tol_inputs)
    if log and W is None and o.window != "off":
        log(f"windowed criterion {window_note}")
    budget = o.budget(tol)
    exact = o.exact
    parameters = {
        "pieces": int(pieces), "stride": int(stride), "method": method, "dtype": "float64",
        "tolerance_inputs": tol_inputs.as_dict(), "tol": tol, "tolerance_model": "linear kinematic bicycle",
        "simplify_threshold": 1e-30, "margin": MARGIN_RULE,
        "margin_a_priori": prep.margin,
        "witness_search": {"per_piece": 4, "rounds": 3, "points": 9},
        "conditions": names, "poses": caps.P,
        "profiles": [c.name for c in classes], "gap_rel": gap, "budget": budget.as_dict(),
        "criterion_solver": solver, "cross_check": list(check), "window_poses": W,
        "window_rule": window_note, "exact_restriction": bool(exact), "workers": int(workers),
        "scheduler": o.scheduler,
        "options": o.as_dict(),
    }
    inputs = dict(inputs or {})
    inputs.setdefault("network", {"fingerprint": network.fingerprint(), "name": network.name})
    inputs.setdefault("captures", {"sha256": captures.sha256, "source": captures.source})
    case_kw = dict(pieces=pieces, method=method, progress=False, batch=batch, profiles=classes,
                   budget=budget, solver=solver, check=check, window=W, exact=exact)
    plan = _Plan(names, parameters, inputs, tol, net, prep, case_kw, caps, dev)
    for name in names:
        key = _case_key(parameters, inputs, name)
        plan.keys[name] = key
        plan.identities[name] = _case_identity(parameters, inputs, name)
        part = ckpt / f"{key}.json" if ckpt else None
        if part is not None and part.exists():
            d = _resumed(part, plan, name, log)
            if d is not None:
                plan.cases[name] = d
                continue
        plan.pending.append((name, part))
    return plan


def _segment(caps, name, memo: dict):
    """(clear, cond) frames of one condition, the same arrays every time they are asked for
    (so a cluster receives each array once)."""
    if name not in memo:
        memo[name] = (caps.clear, caps.clear) if name == "clear" else caps.segment(name)
    return memo[name]


def _run(plans, o: CertifyOptions, log, progress: bool) -> None:
    """Certify every pending case of every plan: in process, in a process pool
    (``workers`` > 1) or on a dask cluster (``scheduler``); each finished case is saved to
    its part as it arrives, so an interrupted run resumes from there."""
    from ..core.names import safe_text
    from ..report.tables import case_to_dict, write_json

    def finished(plan, name, part, d):
        plan.cases[name] = d
        if part is not None:  # with what it was computed from, which a resumed run must match
            write_json(part, {**d, PART: {"key": plan.keys[name], "identity": plan.identities[name]}})
        if log:
            who = f"{safe_text(plan.net.name)}/" if len(plans) > 1 else ""
            log(f"{who}{safe_text(name)}: {d['verdict']} in {sum(d['timings'].get(k, 0.0) for k in ('bounds_s', 'witness_s', 'refine_s')):.1f} s")

    memo = {}
    # the conditions other than clear (the long ones) first
    todo = sorted(((plan, name, part) for plan in plans for name, part in plan.pending),
                  key=lambda t: t[1] == "clear")
    if not todo:
        return
    cpu = all(p.dev.type == "cpu" for p in plans)
    if o.scheduler is not None or (o.workers > 1 and len(todo) > 1 and cpu):
        # the processes started here: a local cluster starts them all, a pool one per case at most
        if o.scheduler == "local" or o.scheduler is None:
            params.workers(o.workers if o.scheduler == "local" else min(o.workers, len(todo)))
        nets = {id(p): _plain_network(p) for p in plans}
        jobs = [((plan, name, part), plan.keys[name], nets[id(plan)], name,
                 *_segment(plan.caps, name, memo), plan.tol, plan.case_kw)
                for plan, name, part in todo]
        if o.scheduler is not None:
            from .cluster import dask_client, describe, on_dask

            with dask_client(o.scheduler, o.workers) as client:
                if log:
                    log(f"dask: {len(jobs)} cases on {o.scheduler} ({describe(client)})")
                for (plan, name, part), d in on_dask(client, jobs):
                    finished(plan, name, part, d)
        else:
            for (plan, name, part), d in _in_workers(jobs, o.workers):
                finished(plan, name, part, d)
        return
    for plan, name, part in todo:
        clear, cond = _segment(plan.caps, name, memo)
        family = make_family(clear, cond, name, device=plan.dev)
        case = certify_case(plan.net, family, plan.tol, prepared=plan.prep,
                            **dict(plan.case_kw, progress=progress))
        finished(plan, name, part, case_to_dict(case))


def _plain_network(plan: _Plan) -> dict:
    from .cluster import plain_network

    return plain_network(plan.net.to(device="cpu"))


def _payload(plan: _Plan) -> dict:
    from ..results.records import stamp

    return stamp({
        "what": "sensopt certificate: certified and exhibited road-averaged steering deviation",
        "notes": _notes(),
        "provenance": provenance(plan.inputs, plan.parameters),
        "tol": plan.tol,
        "cases": [plan.cases[name] for name in plan.names],
    })


def _in_workers(jobs, workers):
    """(tag, record) for every job (as :func:`sensopt.certification.cluster.on_dask` takes them), as the
    pool's one-thread processes finish them."""
    from concurrent.futures import as_completed

    from .cluster import run_case
    from ..core.workers import one_thread_pool

    with one_thread_pool(min(workers, len(jobs))) as pool:
        futures = {pool.submit(run_case, *job[2:]): job[0] for job in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _resumed(part: Path, plan: _Plan, name: str, log) -> dict | None:
    """A saved case when its part verifies; None to recompute.

    A part is taken only when its digest matches, this sensopt (version and commit) wrote
    it, it records that it was computed from this run's inputs (model and captures hashes,
    every verdict-changing parameter, the condition: :func:`_case_identity`), and its case
    passes the self-check of a result's case (:meth:`sensopt.results.records.CaseRecord.from_dict`,
    at this run's tol) for this run's model, condition and poses. A part is only a cache:
    one that was edited, renamed from another run, written by another sensopt, truncated or
    of the wrong shape is recomputed, and a warning says why.
    """
    from ..core.names import safe_text
    from ..core.storage import INTEGRITY, IntegrityError, code_version, read_json

    why = None
    try:
        d = read_json(part, what="resume part")
        rec = d.get(PART)
        if d[INTEGRITY]["code"] != code_version():
            why = "was written by another sensopt version or commit"
        elif not isinstance(rec, dict) or "identity" not in rec:
            why = "does not record what it was computed from (written by an older sensopt)"
        elif rec["identity"] != plan.identities[name]:
            why = (f"was computed from other inputs ({_first_difference(rec['identity'], plan.identities[name])} "
                   "differs from this run's)")
        else:
            d = {k: v for k, v in d.items() if k not in (INTEGRITY, PART)}
            try:
                case = CaseRecord.from_dict(d, "its case", plan.tol)
            except ResultError as exc:
                why = f"does not agree with itself ({exc})"
            else:
                if (case.model, case.condition, case.poses) != (plan.net.name, name, plan.caps.P):
                    why = (f"is the case {case.model}/{case.condition} of {case.poses} poses, not "
                           f"{plan.net.name}/{name} of {plan.caps.P}")
    except IntegrityError as exc:
        why = exc.reason
    if why is None:
        if log:
            log(f"{safe_text(name)}: resumed from {part}")
        return d
    # a warning even when quiet: something changed a file sensopt wrote
    logging.getLogger("sensopt").warning(f"{safe_text(name)}: saved part {part} {safe_text(why)}; recomputing it")
    return None


def _window(window, caps, tol_inputs):
    """(W, how it was chosen) for the localised criterion; ``window`` as CertifyOptions
    normalised it: "off", "auto" or a whole number of poses."""
    if window == "off":
        return None, "off"
    if window == "auto":
        if caps.station is None or caps.P < 2:
            return None, "auto: skipped, the captures have no stations (pass --window N)"
        spacing = float(np.median(np.diff(caps.station)))
        try:
            W = window_poses(tol_inputs, spacing)
        except ToleranceError as exc:  # the stations' fault: say whose
            raise ToleranceError(f"{caps.source or 'captures'}: window auto: {exc} (pass --window N)") from None
        return W, (f"auto: ceil(speed {tol_inputs.speed:g} m/s x T_cl {tol_inputs.t_cl:g} s / "
                   f"pose spacing {spacing:.3f} m) = {W}")
    return int(window), "set by the user"


def _notes() -> dict:
    from ..report.tables import NOTES

    return dict(NOTES)
