"""Certifying the cross-track error itself: no fitted horizon, the closed loop's own dynamics.

For one student of a world study and one condition, per direction of the tour:

1. the student's clear centre-start lap and its feedback, identified at every tick from
   offset renders (:mod:`.feedback`), and the linear closed-loop error model of the world's
   loop along it (:mod:`.errormodel`), validated against driven bias laps;
2. **every tick captured**: the clear and the condition frame rendered at every command
   tick of the nominal lap (float64, as the driven student sees them), so the per-tick
   deviation ``D_t(s) = f(x_t(s)) - f(x_t(0))`` is bounded soundly at every tick by the
   bound engine (``pieces`` pieces of [0, 1]); nothing between ticks is interpolated;
3. the certified and exhibited worst CTE per profile class
   (:class:`sensopt.criterion.cte.CteProblem`), plus a model-error allowance: by default the
   model's largest error on a lap's worst |CTE| against the driven bias laps (``validated``);
   or the envelope ``|H| @ rho`` (``rho``: the feedback fit's residual per tick, every tick's
   residual taken adversarially at once, which the driven laps never approach);
4. the worse side's witness driven round the lap in the world (pixel blend, the same loop),
   and replayed through the nonlinear vehicle in CasADi (:mod:`.nonlinear`).

What is sound and what is not: the deviation bounds are sound (the bound engine on the
frames the student sees) and the maximisation over each class is exact or sound for the
model. The error model (linear, with fitted feedback, the disturbance taken at the nominal
pose) is a model, and its allowance is measured on driven laps, not proved. The verdict
therefore reads *certified on the validated model*; ``violated`` needs a driven lap that
leaves the lane.

The verdict is :func:`sensopt.core.verdict.cte_verdict` of the certified worst |CTE| (the
clear lap's own CTE included, tick by tick), the budget and whether a driven witness leaves
the lane. The identified models and every case's record are kept in a cache folder under
:mod:`sensopt.core.cache`'s rule (inputs' digest and code version); :func:`cte_cases`
gives each certify case its typed ``cte`` and ``lap_mean_calibrated`` sections.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..bounds import PieceSet, bound_family
from ..bounds.piecewise import SegmentBounder
from ..certification.witness import evaluate
from ..core import cache
from ..core.verdict import cte_verdict, decide, driven_leaves_lane
from ..criterion.cte import MAX_SOLVES, TAIL_M, CteProblem
from ..criterion.profile import parse_profiles
from ..family import make_family
from ..results.records import CaseRecord
from ..results.sections import CteRecord, LapMeanCalibrated
from ..sim.conditions import get_condition
from ..sim.laps import LAP_OFFSETS, _where, drive, start_states
from ..sim.render import Camera, render_crop
from ..sim.vehicle import cte_budget
from .calibrate import linear_t_cl
from .confirm import _student_sha  # the student's file digest, as the drive parts key it
from .drive import CACHE, _frames
from .errormodel import error_model, lap_worst_error, validate
from .feedback import STENCIL, Feedback, identify, nominal_lap
from .nonlinear import replay_linear_policy

CTE_CLASSES = "circle,square,triangle,rate:0.1,segments:3,monotone"
DRIVEN_CLASSES = ("square", "triangle")  # whose witnesses are driven in the world


@dataclass(frozen=True)
class CteOptions:
    """Options of the CTE criterion; every default stated here once."""

    pieces: int = 8  # pieces of [0, 1] per tick
    method: str = "fast"  # the bound engine's method
    grid: int = 17  # strengths sampled per tick for the exhibited side
    classes: str = CTE_CLASSES
    # the model-error allowance added to the certified CTE: "validated" (the largest error of
    # the model's worst |CTE| against the driven bias laps, per student), "envelope" (|H| @ the
    # feedback fit's residual: every tick's residual adversarial at once), or "none"
    model_error: str = "validated"
    drive: bool = True  # drive the witnesses in the world
    nonlinear: bool = True  # replay the worst case through the CasADi vehicle
    budget_m: float | None = None  # default: (lane - vehicle width) / 2
    refine_rounds: int = 12  # rounds of targeted piece splitting for the triangle (0: none)

    def __post_init__(self):
        if self.model_error not in MODEL_ERRORS:
            raise ValueError(f"model_error must be one of {', '.join(MODEL_ERRORS)}, got {self.model_error!r}")

    def as_dict(self) -> dict:
        return asdict(self)


MODEL_ERRORS = ("validated", "envelope", "none")


def validated_margin(models) -> float:
    """The model's largest error on a lap's worst |CTE| over the validation laps of every
    direction (m): the allowance the ``validated`` rule adds."""
    vals = [m.validation for m in models]
    if any(v is None for v in vals):
        raise ValueError("the validated model-error rule needs the driven validation laps")
    return max(lap_worst_error(v["laps"]) for v in vals)


# ------------------------------------------------------------------------------ models


@dataclass(frozen=True)
class LapModel:
    """One direction: the nominal lap, its feedback, its error model and validation."""

    lap: object
    feedback: object
    model: object
    validation: dict | None


def _study_identity(built, student_sha: str) -> dict:
    return {"study": built.config.name, "digest": (built.manifest or {}).get("digest"), "student": student_sha}


def lap_models(built, student: str, parts: Path | None = None, validate_laps: bool = True,
               log=None) -> list:
    """The :class:`LapModel` of every direction of the tour, kept in ``parts``."""
    spec = built.config.spec
    net = built.network(student)
    sha = _student_sha(built, student)
    out = []
    for k, direction in enumerate(spec.tour.directions):
        t0 = time.perf_counter()
        lap = nominal_lap(spec, net, k)
        ident = {"what": "feedback", **_study_identity(built, sha), "direction": direction,
                 "loop": spec.loop.as_dict(), "stencil": STENCIL}

        def fit(lap=lap) -> dict:
            fb = identify(spec, net, lap)
            return {f: getattr(fb, f).tolist() for f in ("k_e", "k_psi", "k_l", "f0", "residual")} | {
                "stencil": [list(o) for o in fb.stencil], "seconds": fb.seconds}

        def fits(rec, lap=lap) -> str | None:  # the fit of this very lap (its ticks and commands)
            k_e, f0 = np.asarray(rec.get("k_e", [])), np.asarray(rec.get("f0", []))
            if k_e.shape != (lap.K,) or f0.shape != lap.u.shape or not np.allclose(f0, lap.u, rtol=0, atol=1e-12):
                return "is not the fit of this lap"
            return None

        rec = cache.cached(cache.entry(parts, ident, prefix="feedback-"), fit, "feedback part", log, fits)
        fb = Feedback(*(np.asarray(rec[f]) for f in ("k_e", "k_psi", "k_l", "f0", "residual")),
                      tuple(tuple(o) for o in rec["stencil"]), rec["seconds"])
        model = error_model(spec, lap, fb)
        val = None
        if validate_laps:
            val = cache.cached(cache.entry(parts, {**ident, "what": "validation"}, prefix="validation-"),
                               lambda lap=lap, model=model: validate(spec, net, lap, model), "validation part", log)
        if log:
            log(f"{student} {direction}: nominal lap {lap.K} ticks, worst |CTE| {np.abs(lap.cte).max():.3f} m; "
                f"feedback k_e median {np.median(fb.k_e):.4f}/m, residual median {np.median(fb.residual):.2e}"
                + (f"; model vs driven bias laps: worst error {val['worst_error_m']:.3f} m" if val else "")
                + f" [{time.perf_counter() - t0:.1f} s]")
        out.append(LapModel(lap, fb, model, val))
    return out


# ------------------------------------------------------------------------------ per tick


def _condition(condition):
    return get_condition(condition) if isinstance(condition, str) else condition


def _condition_name(condition) -> str:
    return condition if isinstance(condition, str) else type(condition).__name__.lower()


def tick_family(spec, lap, condition, clear=None):
    """The family of every command tick of ``lap``: clear and condition crops at its poses
    (``condition`` a name or a condition object; ``clear`` the clear crops if at hand)."""
    poses = lap.pose[: lap.K]
    if clear is None:
        clear = render_crop(lap.route, poses, _condition("clear"), spec.crop)
    cond = render_crop(lap.route, poses, _condition(condition), spec.crop)
    return make_family(clear, cond, _condition_name(condition))


def drive_witness(spec, net, lap, condition, witness) -> dict:
    """The centre-start lap of ``lap``'s direction with the student seeing the pixel blend at
    the witness's strength, read at the car's station (linear between tick stations)."""
    K = lap.K
    st_knots = lap.station[:K].copy()
    keep = np.concatenate([[True], np.diff(st_knots) > 0])  # a lap's end may wrap past 0
    st_knots, values = st_knots[keep], np.asarray(witness, dtype=np.float64)[keep]
    clear, cond = get_condition("clear"), _condition(condition)
    cam = Camera()

    def policy(states, active_index):
        st, _ = _where(lap.route, states)
        s = np.clip(np.interp(st, st_knots, values), 0.0, 1.0)
        x = _frames(lap.route, states, s, clear, cond, spec.crop, cam, False, CACHE)
        with torch.no_grad():
            return np.asarray(net(torch.as_tensor(x)).numpy(), dtype=np.float64).reshape(-1)

    budget = cte_budget(params=spec.params)
    (r,) = drive(lap.route, policy, start_states(lap.route, [LAP_OFFSETS[1]]), spec.params,
                 budget=budget, loop=spec.loop)
    return {"passed": bool(r.passed), "verdict": r.verdict, "margin_m": float(r.margin),
            "worst_cte_m": float(r.worst_cte), "fail_step": r.fail_step,
            "steps": int(r.steps), "cte_m": np.round(r.cte, 4).tolist()}


def cte_problem(spec, net, lm, condition, options: CteOptions = CteOptions(), margin: float = 0.0,
                clear=None):
    """(CteProblem, its SegmentBounder, the uniform PiecewiseBounds, bound seconds) of one
    direction's lap model ``lm`` under ``condition``; (None, ...) when the family is vacuous.
    ``margin``: the validated model error (m), used when ``options.model_error`` says so."""
    t0 = time.perf_counter()
    fam = tick_family(spec, lm.lap, condition, clear)
    if fam.vacuous:
        return None, None, None, 0.0
    bounder = SegmentBounder(net, fam, options.method)
    pb = bound_family(net, fam, pieces=options.pieces, method=options.method, bounder=bounder)
    t_bounds = time.perf_counter() - t0
    grid = np.linspace(0.0, 1.0, options.grid)
    f0 = pb.f0
    dgrid = evaluate(net.forward, fam, np.broadcast_to(grid, (fam.P, grid.size)).copy()) - f0[:, None]

    def deviations(profile):
        s = np.clip(np.asarray(profile, dtype=np.float64), 0.0, 1.0)
        return evaluate(net.forward, fam, s[:, None])[:, 0] - f0

    env = {"validated": np.full(lm.model.K + 1, float(margin)),
           "envelope": np.abs(lm.model.H) @ lm.feedback.residual,
           "none": np.zeros(lm.model.K + 1)}[options.model_error]
    prob = CteProblem(lm.model.H, lm.model.cte0, env, PieceSet.from_bounds(pb), (grid, dgrid), deviations,
                      ticks_per_pose=spec.capture_every)
    return prob, bounder, pb, t_bounds


def certify_cte(built, student: str, condition: str, options: CteOptions = CteOptions(),
                models: list | None = None, parts: Path | None = None, log=None) -> dict:
    """The CTE criterion of one case (see the module note); a JSON-ready record (its typed
    form: :class:`~sensopt.results.sections.CteRecord`, as :func:`cte_cases` gives it)."""
    t_start = time.perf_counter()
    spec = built.config.spec
    net = built.network(student)
    budget = options.budget_m if options.budget_m is not None else cte_budget(params=spec.params)
    models = models if models is not None else lap_models(built, student, parts, log=log)
    classes = [c for c in parse_profiles(options.classes) if c.window is None]
    margin = validated_margin(models) if options.model_error == "validated" else 0.0
    per_dir = []
    for lm in models:
        lap, model, fb = lm.lap, lm.model, lm.feedback
        prob, bounder, pb, t_bounds = cte_problem(spec, net, lm, condition, options, margin)
        if prob is None:
            return {"vacuous": True, "condition": _condition_name(condition), "student": student}
        first = [c for c in classes if c.kind in ("circle", "single")]  # on the uniform pieces
        outs = {c.name: prob.solve(c) for c in first}
        refined = prob.refine(bounder, rounds=options.refine_rounds) if options.refine_rounds else None
        outs.update({c.name: prob.solve(c) for c in classes if c not in first})
        outs = {c.name: outs[c.name] for c in classes}
        per_dir.append({"lap": lap, "model": model, "fb": fb, "outcomes": outs, "problem": prob,
                        "bounds_s": t_bounds, "margin": pb.margin, "val": lm.validation, "refined": refined})
        if log:
            tri = outs.get("triangle")
            log(f"{student}/{_condition_name(condition)} {lap.direction}: {lap.K} ticks bounded in {t_bounds:.1f} s"
                + (f"; triangle worst |CTE| certified {tri.worst():.3f} m, exhibited {tri.worst('exhibited'):.3f} m"
                   if tri else "") + (f" ({refined['pieces']} pieces after {refined['rounds']} rounds)" if refined else ""))
    classes_out = {}
    worst_case = None
    driven_cte = {}  # direction -> {class: the driven witness's CTE per tick}
    for c in classes:
        best = max(per_dir, key=lambda d: d["outcomes"][c.name].worst())
        o = best["outcomes"][c.name]
        side = o.worse_side()
        sd = o.hi if side == "hi" else o.lo
        ex_side = o.worse_side("exhibited")
        exs = o.hi if ex_side == "hi" else o.lo
        rec = {
            "certified_worst_cte_m": o.worst(), "exhibited_worst_cte_m": o.worst("exhibited"),
            "certified_without_model_error_m": o.worst("model"),
            "gap_m": o.worst() - o.worst("exhibited"),
            "direction": best["lap"].direction, "side": side, "tick": sd.tick,
            "station_m": float(best["lap"].station[sd.tick]),
            "certified_hi_m": o.hi.certified, "certified_lo_m": o.lo.certified,
            "exhibited_hi_m": o.hi.exhibited, "exhibited_lo_m": o.lo.exhibited,
            "per_direction": {d["lap"].direction: d["outcomes"][c.name].worst() for d in per_dir},
            "witness": np.round(exs.witness, 6).tolist(), "witness_side": ex_side,
            "solves": {"hi": o.hi.solves, "lo": o.lo.solves}, "seconds": o.seconds, **o.info,
        }
        if options.drive and c.name in DRIVEN_CLASSES:
            rec["driven"] = drive_witness(spec, net, best["lap"], condition, exs.witness)
            driven_cte.setdefault(best["lap"].direction, {})[c.name] = rec["driven"].pop("cte_m")
        classes_out[c.name] = rec
        if worst_case is None or o.worst() > worst_case[1].worst():
            worst_case = (best, o, c.name)
    best, o, cname = worst_case
    nonlinear = None
    if options.nonlinear:
        ex_side = o.worse_side("exhibited")
        w = (o.hi if ex_side == "hi" else o.lo).witness
        d = best["problem"].evaluate(w)
        nonlinear = replay_linear_policy(spec, best["lap"], best["fb"], best["model"], d)
        nonlinear["class"] = cname
    driven = [r["driven"] for r in classes_out.values() if "driven" in r]
    cert_worst = max(r["certified_worst_cte_m"] for r in classes_out.values())
    leaves = [r for r in driven if driven_leaves_lane(r)]  # beyond the reproducibility margin
    verdict = cte_verdict(cert_worst, budget, bool(leaves))

    def r4(a):
        return np.round(np.asarray(a, dtype=np.float64), 4).tolist()

    traces = []  # per direction, per tick k = 0 .. K (the figures' CTE traces)
    for d in per_dir:
        p = d["problem"]  # its pieces are the refined ones the triangle was solved on
        tri = d["outcomes"].get("triangle") or max(d["outcomes"].values(), key=lambda o: o.worst("exhibited"))
        ex_side = tri.worse_side("exhibited")
        traces.append({
            "station_m": r4(d["lap"].station), "clear_cte_m": r4(d["lap"].cte),
            # the triangle's certified CTE per tick, the model-error allowance included (as
            # the verdict reads it): a bound on every class at every tick
            "certified_hi_m": r4(p.cte0 + p.free_bound(1.0) + p.env),
            "certified_lo_m": r4(p.cte0 - p.free_bound(-1.0) - p.env),
            "exhibited_m": r4(p.response(p.evaluate((tri.hi if ex_side == "hi" else tri.lo).witness))),
            "exhibited_class": tri.profile_class, "exhibited_side": ex_side,
            "driven_cte_m": driven_cte.get(d["lap"].direction, {}),  # per class, the driven lap's ticks
        })
    return {
        "student": student, "condition": condition, "vacuous": False, "verdict": verdict,
        "budget_m": budget, "certified_worst_cte_m": cert_worst,
        "exhibited_worst_cte_m": max(r["exhibited_worst_cte_m"] for r in classes_out.values()),
        "driven_worst_cte_m": max((r["worst_cte_m"] for r in driven), default=None),
        "driven_leaves_lane": bool(leaves), "margin_m": budget - cert_worst,
        "classes": classes_out, "nonlinear": nonlinear,
        "model_error": {"rule": options.model_error, "validated_margin_m": margin if options.model_error == "validated"
                        else None, "residual_envelope_max_m": max(float((np.abs(d["model"].H) @ d["fb"].residual).max())
                                                                  for d in per_dir)},
        "laps": [{"direction": d["lap"].direction, "ticks": d["lap"].K, "refined": d["refined"],
                  "clear_worst_cte_m": float(np.abs(d["lap"].cte).max()),
                  "model_error_max_m": float(d["problem"].env.max()),
                  "bound_margin": d["margin"], "bounds_seconds": d["bounds_s"],
                  "feedback": d["fb"].summary(),
                  "feedback_per_tick": {"k_e_per_m": np.round(d["fb"].k_e, 6).tolist(),
                                        "k_psi_per_rad": np.round(d["fb"].k_psi, 6).tolist(),
                                        "residual": np.round(d["fb"].residual, 7).tolist(),
                                        "station_m": np.round(d["lap"].station[: d["lap"].K], 3).tolist()},
                  "model": {k: v for k, v in d["model"].info.items() if k != "feedback"},
                  "validation": d["val"], "trace": tr} for d, tr in zip(per_dir, traces)],
        "options": options.as_dict(), "loop": spec.loop.as_dict(), "tail_m": TAIL_M, "max_solves": MAX_SOLVES,
        "ticks_captured": "every command tick of the nominal lap",
        "sound": "deviation bounds only; the error model is fitted and validated (see laps.validation)",
        "seconds": time.perf_counter() - t_start,
    }




# ------------------------------------------------------------------------------ cases


def calibrated_t_cl(built, models) -> dict:
    """The constant bias the error model says leaves the lane first (any direction, either
    sign), and the T_cl at which the seed paper's linear tol equals it."""
    spec = built.config.spec
    budget = cte_budget(params=spec.params)
    crit = [b for m in models for b in m.model.critical_bias(budget).values() if b]
    if not crit:
        return {"b_crit": None, "t_cl_s": None}
    b = min(crit)
    return {"b_crit": b, "t_cl_s": linear_t_cl(b, spec.params), "from": "the error model's constant-bias response"}


def _lap_mean_at(case: CaseRecord, tol: float) -> str:
    """The lap-mean (triangle) verdict of a certify case at another tol."""
    k = case.classes["triangle"]
    return decide(*k.certified, *k.exhibited, tol)


def cte_cases(built, cases, options: CteOptions = CteOptions(), parts: Path | None = None,
              log=None, student: str | None = None) -> dict:
    """:func:`certify_cte` for every non-vacuous certify case (records or their JSON; none is
    changed): ``{model/condition: sections}``, the sections of each case, ``cte`` (a
    :class:`~sensopt.results.sections.CteRecord`; None for a vacuous case) and, but for a
    vacuous case, ``lap_mean_calibrated`` (the lap-mean verdict at the model-calibrated
    T_cl; None where no constant bias leaves the lane). Each case's record is kept in
    ``parts`` (:mod:`sensopt.core.cache`)."""
    models, out = {}, {}
    for c in cases:
        c = c if isinstance(c, CaseRecord) else CaseRecord.from_dict(c, "case")
        if c.vacuous:
            out[c.name] = {"cte": None}
            continue
        name = student or c.model
        if name not in models:
            models[name] = lap_models(built, name, parts, log=log)
        ident = {"what": "cte", **_study_identity(built, _student_sha(built, name)), "condition": c.condition,
                 "options": options.as_dict()}
        rec = cache.cached(cache.entry(parts, ident, prefix="cte-"),
                           lambda: certify_cte(built, name, c.condition, options, models[name], parts, log),
                           "CTE part", log)
        cal = calibrated_t_cl(built, models[name])
        where = f"the CTE of {c.name}"
        out[c.name] = {"cte": CteRecord.from_dict(cache.json_value({**rec, "calibrated_t_cl": cal}), where),
                       "lap_mean_calibrated": None if cal["b_crit"] is None else LapMeanCalibrated.from_dict(
                           {"t_cl_s": cal["t_cl_s"], "tol": cal["b_crit"], "verdict": _lap_mean_at(c, cal["b_crit"])},
                           f"{where}: lap_mean_calibrated")}
    return out


__all__ = ["CTE_CLASSES", "CteOptions", "LapModel", "calibrated_t_cl", "certify_cte", "cte_cases", "cte_problem", "validated_margin",
           "drive_witness", "lap_models", "tick_family"]
