"""A sweep of condition strength: both criteria against driven laps, point by point.

For every condition kind and every value of its physical parameter in :data:`SWEEP`
(fog density, sun altitude, night ambient; the study's own value among them), and every
student of a world study:

* **lap mean**: the condition rendered at the study's captured poses (stored as 8-bit
  frames, as the study's captures are), the per-pose bounds on ``lap_pieces`` pieces, and
  the triangle class's certified worst |mean D| (:func:`sensopt.criterion.certified`); its
  verdict at a horizon T_cl is ``certified`` when that is within tol(T_cl);
* **CTE**: :func:`.cte.certify_cte`'s machinery on every tick of the student's nominal
  laps, with ``cte_pieces`` pieces, for the triangle class: certified and exhibited worst
  |CTE|; ``certified`` when within the budget;
* **driven**: the rendered condition (s = 1 at every tick) driven round the centre-start
  lap of every direction, and, when those keep the lane, the CTE triangle witness driven
  round its direction's lap. The point *passes* when every driven lap keeps the lane.

The summary counts, over the points, how often each verdict agrees with the driven laps
(``certified`` with a pass, not certified with a failure): the CTE verdict, and the lap
mean at its best single T_cl (the horizon that makes it agree most often, searched over
every threshold the data allows). It also checks that the certified worst CTE is never
below the driven worst CTE. Points are kept in ``parts`` as they finish
(:mod:`sensopt.core.cache`'s rule), so a killed sweep resumes.
"""
from __future__ import annotations

import math
import time
from concurrent.futures import as_completed
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..bounds import bound_family
from ..core import cache
from ..core.provenance import provenance
from ..core.verdict import CERTIFIED, cte_verdict
from ..core.workers import one_thread_pool
from ..criterion import certified
from ..family import make_family
from ..sim.conditions import get_condition
from ..sim.laps import LAP_OFFSETS, start_states
from ..sim.render import render_crop
from ..sim.vehicle import cte_budget
from ..study.studies import build_study, load_study
from ..vehicle.inputs import linear_tolerance
from .calibrate import linear_t_cl, tolerance_inputs
from .cte import CteOptions, cte_problem, drive_witness, lap_models, validated_margin
from .falsify import FalsifyOptions, falsify

SWEEP = {
    "fog": ("density", (0.004, 0.008, 0.015, 0.03, 0.05, 0.08)),
    "low_sun": ("altitude_deg", (40.0, 25.0, 15.0, 10.0, 7.0, 4.0)),
    "night": ("ambient", (0.9, 0.7, 0.5, 0.35, 0.22, 0.1)),
}


def points(conditions=None) -> list:
    """(kind, parameter, value) of every sweep point, the kinds interleaved (so a sweep cut
    short has covered every kind about equally)."""
    kinds = [k for k in SWEEP if not conditions or k in conditions]
    n = max(len(SWEEP[k][1]) for k in kinds) if kinds else 0
    return [(k, SWEEP[k][0], SWEEP[k][1][i]) for i in range(n) for k in kinds if i < len(SWEEP[k][1])]


def _cond(kind, param, value):
    return replace(get_condition(kind), **{param: value})


_MODELS, _CLEAR, _CAPTURES = {}, {}, {}  # per process: what every point of a study shares


def _models(built, student, parts):
    key = (built.config.name, student)
    if key not in _MODELS:
        _MODELS[key] = lap_models(built, student, parts)
    return _MODELS[key]


def _clear_frames(built, student, models) -> list:
    """The clear crops at every tick of each direction's nominal lap (rendered once)."""
    key = (built.config.name, student)
    if key not in _CLEAR:
        _CLEAR[key] = [render_crop(lm.lap.route, lm.lap.pose[: lm.lap.K], get_condition("clear"),
                                   built.config.spec.crop) for lm in models]
    return _CLEAR[key]


def _captures(built):
    if built.config.name not in _CAPTURES:
        _CAPTURES[built.config.name] = built.captures()
    return _CAPTURES[built.config.name]


def _lap_mean(built, net, cond, pieces, method):
    spec = built.config.spec
    caps = _captures(built)
    tour = spec.tour
    k, st = tour.split(np.asarray(caps.station))
    frames = np.empty_like(caps.clear)
    for i, route in enumerate(tour.routes):
        m = k == i
        if m.any():
            frames[m] = render_crop(route, np.asarray(caps.pose)[m], cond, spec.crop)
    frames = np.round(frames * 255.0) / 255.0  # the study's captures are 8-bit
    fam = make_family(caps.clear, frames, type(cond).__name__.lower())
    pb = bound_family(net, fam, pieces=pieces, method=method)
    tri = certified("triangle", pb)
    return {"certified_worst": max(abs(tri.lo), abs(tri.hi)), "lo": tri.lo, "hi": tri.hi,
            "circle_mean": float((pb.f1 - pb.f0).mean())}


def cte_part(spec, net, models, cond, pieces, method, budget, refine_rounds, margin, clear=None):
    """Per direction (lap model, triangle CteOutcome) with the validated model-error
    allowance ``margin``, refined until the verdict against ``budget`` is decided (or
    ``refine_rounds`` are spent); ``clear``: each direction's clear tick crops, if at hand."""
    out = []
    for lm, cl in zip(models, clear or [None] * len(models)):
        prob, bounder, _, _ = cte_problem(spec, net, lm, cond, CteOptions(pieces=pieces, method=method,
                                                                          grid=pieces + 1), margin, cl)
        if refine_rounds:
            prob.refine(bounder, budget=budget, rounds=refine_rounds)
        out.append((lm, prob.triangle()))
    return out


def sweep_point(built, student, kind, param, value, cte_pieces=4, lap_pieces=8, method="fast",
                refine_rounds=12, parts=None) -> dict:
    """One point of the sweep (see the module note); a JSON-ready record."""
    t0 = time.perf_counter()
    spec = built.config.spec
    net = built.network(student)
    cond = _cond(kind, param, value)
    budget = cte_budget(params=spec.params)
    models = _models(built, student, parts)
    lap_mean = _lap_mean(built, net, cond, lap_pieces, method)
    margin = validated_margin(models)
    per = cte_part(spec, net, models, cond, cte_pieces, method, budget, refine_rounds, margin,
                   _clear_frames(built, student, models))
    driven = []
    for lm, _ in per:
        r = drive_witness(spec, net, lm.lap, cond, np.ones(lm.lap.K))
        r.pop("cte_m")
        driven.append({"what": f"s = 1, {lm.lap.direction}", **r})
    lm, tri = max(per, key=lambda t: t[1].worst())
    if all(d["passed"] for d in driven):
        side = tri.worse_side("exhibited")
        w = (tri.hi if side == "hi" else tri.lo).witness
        r = drive_witness(spec, net, lm.lap, cond, w)
        r.pop("cte_m")
        driven.append({"what": f"triangle witness ({side}), {lm.lap.direction}", **r})
    cert = max(t.worst() for _, t in per)
    return {
        "student": student, "kind": kind, "parameter": param, "value": value,
        "lap_mean": lap_mean,
        "cte": {"certified_worst_cte_m": cert, "exhibited_worst_cte_m": max(t.worst("exhibited") for _, t in per),
                "certified_without_model_error_m": max(t.worst("model") for _, t in per),
                "model_error_m": margin,
                "certified": cte_verdict(cert, budget, False) == CERTIFIED, "budget_m": budget},
        "driven": driven, "passed": all(d["passed"] for d in driven),
        "driven_worst_cte_m": max(d["worst_cte_m"] for d in driven),
        "options": {"cte_pieces": cte_pieces, "lap_pieces": lap_pieces, "method": method,
                    "refine_rounds": refine_rounds},
        "seconds": time.perf_counter() - t0,
    }


def best_threshold(lm: np.ndarray, keeps: np.ndarray) -> tuple:
    """(agreements, threshold): the lap mean certifies a point when its certified worst is
    within the threshold (tol at some T_cl); the threshold, among every one the data allows,
    that agrees most often with ``keeps`` (the points whose laps keep the lane)."""
    cuts = np.concatenate([[0.0], np.sort(lm), [np.inf]])
    best = (-1, None)
    for i in range(len(cuts) - 1):
        thr = 0.5 * (cuts[i] + cuts[i + 1]) if math.isfinite(cuts[i + 1]) else cuts[i] * 2 + 1e-9
        agree = int(np.sum((lm <= thr) == keeps))
        if agree > best[0]:
            best = (agree, thr)
    return best


def summarise(records: list, params) -> dict:
    """Agreement counts of both criteria with the driven laps, and the CTE soundness check."""
    n = len(records)
    passed = np.array([r["passed"] for r in records])
    cte_ok = np.array([r["cte"]["certified"] for r in records])
    agree_cte = int(np.sum(cte_ok == passed))
    lm = np.array([r["lap_mean"]["certified_worst"] for r in records])
    agree_lm, thr = best_threshold(lm, passed)
    t_cl = None
    if thr and thr > 0:  # tol = 2 L B / (v^2 T^2 delta_max) inverted
        t_cl = linear_t_cl(thr, params)
    tol_185 = linear_tolerance(tolerance_inputs(params, t_cl=1.85))
    agree_185 = int(np.sum((lm <= tol_185) == passed))
    below = [r for r in records if r["cte"]["certified_worst_cte_m"] < r["driven_worst_cte_m"]]
    return {"points": n, "driven_pass": int(passed.sum()),
            "cte_agrees": agree_cte, "lap_mean_best_agrees": agree_lm, "lap_mean_best_tol": thr,
            "lap_mean_best_t_cl_s": t_cl, "lap_mean_1.85s_agrees": agree_185, "tol_1.85s": tol_185,
            "certified_below_driven": len(below),
            "certified_below_driven_points": [f"{r['student']} {r['kind']} {r['parameter']}={r['value']}"
                                              for r in below]}


def _prebuild(args):
    name, student, parts = args
    torch.set_num_threads(1)
    _models(build_study(load_study(name)), student, parts)


def _job(args):
    name, student, kind, param, value, opts, parts = args
    torch.set_num_threads(1)
    built = build_study(load_study(name))
    return sweep_point(built, student, kind, param, value, parts=parts, **opts)


def _run_points(built, students, conditions, parts, workers, log, what, opts, job, extra, here, line) -> list:
    """Every (point, student) of the sweep, each kept in ``parts`` as it finishes under the
    cache's rule (identity: ``what``, the study's build, the student, the point, ``opts``), so
    a killed sweep resumes. A point is computed by ``job((study, student, kind, parameter,
    value, *extra))`` in a pool of ``workers`` processes, or by ``here(student, kind,
    parameter, value)`` in this one; ``line(record)`` is logged as each finishes."""
    jobs, records, entries = [], {}, []
    for (kind, param, value), student in ((p, s) for p in points(conditions) for s in students):
        e = cache.entry(parts, {"what": what, "study": built.config.name,
                                "digest": (built.manifest or {}).get("digest"), "student": student, "kind": kind,
                                "parameter": param, "value": value, "options": opts}, prefix=f"{what}-")
        entries.append(e)
        rec, why = cache.load(e, f"{what} part")
        if rec is not None:
            records[e.key] = rec
            continue
        if why and log:
            log(f"{what} part {e.name} not reused: it {why}; computing it again")
        jobs.append((e, (student, kind, param, value)))

    def done(e, rec):
        records[e.key] = rec
        cache.store(e, rec)
        if log:
            log(line(rec))

    if workers > 1 and len(jobs) > 1:
        with one_thread_pool(workers) as ex:
            futs = {ex.submit(job, (built.config.name, *point, *extra)): e for e, point in jobs}
            for f in as_completed(futs):
                done(futs[f], f.result())
    else:
        for e, point in jobs:
            done(e, here(*point))
    return [records[e.key] for e in entries]


def run_sweep(built, students=None, conditions=None, parts=None, workers: int = 1, log=None,
              **opts) -> dict:
    """Every point of every student (resumed from ``parts``); ``{"points", "summary"}``."""
    students = list(students or [s for s, _, _ in built.students])
    parts = Path(parts) if parts else None
    if workers > 1 and parts is not None and len(students) > 1:
        with one_thread_pool(min(workers, len(students))) as ex:
            list(ex.map(_prebuild, [(built.config.name, s, str(parts)) for s in students]))
    if workers <= 1:
        for student in students:
            _models(built, student, parts)  # identified (and cached) once

    def line(rec):
        return (f"{rec['student']} {rec['kind']} {rec['parameter']}={rec['value']}: driven "
                f"{'pass' if rec['passed'] else 'FAIL'} (worst {rec['driven_worst_cte_m']:.3f} m), "
                f"CTE certified {rec['cte']['certified_worst_cte_m']:.3f} m, lap mean "
                f"{rec['lap_mean']['certified_worst']:.5f} [{rec['seconds']:.0f} s]")

    recs = _run_points(built, students, conditions, parts, workers, log, "strength", opts, _job,
                       (opts, str(parts) if parts else None),
                       lambda *point: sweep_point(built, *point, parts=parts, **opts), line)
    return {"points": recs, "summary": summarise(recs, built.config.spec.params)}


def sweep_record(built, sweep: dict, students, **opts) -> dict:
    """The JSON record of a sweep (``world strengths --out``): its points and summary, with
    their provenance (the study's build, the students' files, the options, the sweep, the loop)."""
    names = students or [s for s, _, _ in built.students]
    manifest = built.manifest or {}
    inputs = {"study": {"name": built.config.name, "digest": manifest.get("digest")},
              "students": {s: manifest.get("files", {}).get(f"{s}.pt") for s in names}}
    return {"what": "sensopt strength sweep: lap-mean and CTE verdicts against driven laps", **sweep,
            "provenance": provenance(inputs, {**opts, "sweep": {k: list(v[1]) for k, v in SWEEP.items()},
                                              "loop": built.config.spec.loop.as_dict()})}


# ------------------------------------------------------------------------------ the falsifier


def falsify_point(built, student, kind, param, value, options: FalsifyOptions) -> dict:
    """The falsifier at one sweep point: the triangle class (any strength per captured pose)
    searched in the world from each direction's centre-line start, the very lap and class
    the CTE certificate covers (a search: a lower bound on the class's worst)."""
    t0 = time.perf_counter()
    spec = built.config.spec
    net = built.network(student)
    cond = _cond(kind, param, value)
    every = options.every or spec.capture_every
    per = []
    for direction, route in zip(spec.tour.directions, spec.tour.routes):
        f = falsify(spec, net, route, cond, "triangle", start_states(route, [LAP_OFFSETS[1]])[0], options)
        per.append({"direction": direction, "worst_cte_m": f.worst_cte_m, "worst_cte_to_fail_m": f.worst_cte_to_fail_m,
                    "leaves_lane": f.leaves_lane, "fail_step": f.fail_step, "steps": f.steps,
                    "constant_worst_cte_m": f.as_dict()["constant_worst_cte_m"], "renders": f.renders,
                    "seconds": f.seconds, "s": [float(v) for v in f.s], "station_m": [float(v) for v in f.station]})
    return {"student": student, "kind": kind, "parameter": param, "value": value, "falsified": per,
            "leaves_lane": any(d["leaves_lane"] for d in per), "worst_cte_m": max(d["worst_cte_m"] for d in per),
            "options": {"beam": options.beam, "levels": list(options.levels), "every": every},
            "seconds": time.perf_counter() - t0}


def _falsify_job(args):
    name, student, kind, param, value, options = args
    torch.set_num_threads(1)
    return falsify_point(build_study(load_study(name)), student, kind, param, value, options)


def run_falsify_sweep(built, students=None, conditions=None, parts=None, workers: int = 1, log=None,
                      options: FalsifyOptions = FalsifyOptions(beam=2)) -> list:
    """:func:`falsify_point` at every point of every student, kept in ``parts`` as they
    finish (a killed sweep resumes)."""
    students = list(students or [s for s, _, _ in built.students])
    parts = Path(parts) if parts else None
    opts = {"beam": options.beam, "levels": list(options.levels), "every": options.every}

    def line(rec):
        return (f"{rec['student']} {rec['kind']} {rec['parameter']}={rec['value']}: falsified worst "
                f"{rec['worst_cte_m']:.3f} m{' LEAVES THE LANE' if rec['leaves_lane'] else ''} [{rec['seconds']:.0f} s]")

    return _run_points(built, students, conditions, parts, workers, log, "falsify", opts, _falsify_job, (options,),
                       lambda *point: falsify_point(built, *point, options), line)


def _point_key(r) -> tuple:
    return (r["student"], r["kind"], r["parameter"], float(r["value"]))


def against_falsifier(sweep_points: list, falsified: list, params) -> dict:
    """The sweep's verdicts judged against the class at the same points. The reference is
    every driven member of the class known there: the falsifier's worst lap, and the sweep's
    own laps (s = 1 and the modelled witness, both members of the triangle class); a point
    *fails its class* when any of them leaves the lane, and its *class worst* is the largest
    of their worst |CTE|. Counted: agreement of the CTE verdict, the lap mean at 1.85 s and
    at its best single T_cl, and the fixed-strength laps with the class verdict; whether the
    certified worst |CTE| is ever below the class worst, and how often within 1.25 times of
    it; how often the falsifier alone drove worse than the sweep's laps."""
    by = {_point_key(r): r for r in falsified}
    pts = [r for r in sweep_points if _point_key(r) in by]
    n = len(pts)
    if not n:
        return {"points": 0}
    fz = [by[_point_key(r)] for r in pts]
    swept_pass = np.array([r["passed"] for r in pts])
    fz_fails = np.array([f["leaves_lane"] for f in fz])
    fails = fz_fails | ~swept_pass
    keeps = ~fails
    cte_ok = np.array([r["cte"]["certified"] for r in pts])
    cert = np.array([r["cte"]["certified_worst_cte_m"] for r in pts])
    fz_worst = np.array([f["worst_cte_m"] for f in fz])
    swept_worst = np.array([r["driven_worst_cte_m"] for r in pts])
    worst = np.maximum(fz_worst, swept_worst)
    fixed = np.array([all(d["passed"] for d in r.get("driven", []) if d.get("what", "").startswith("s = 1"))
                      if r.get("driven") else r["passed"] for r in pts])
    lm = np.array([r["lap_mean"]["certified_worst"] for r in pts])
    tol_185 = linear_tolerance(tolerance_inputs(params, t_cl=1.85))
    best = best_threshold(lm, keeps)
    name = [f"{r['student']} {r['kind']} {r['parameter']}={r['value']}" for r in pts]
    below = [m for m, c, w in zip(name, cert, worst) if c < w]
    return {"points": n, "class_keeps_lane": int(keeps.sum()), "falsifier_keeps_lane": int((~fz_fails).sum()),
            "sweep_laps_keep_lane": int(swept_pass.sum()), "fixed_strength_keeps_lane": int(fixed.sum()),
            "fixed_strength_agrees_with_class": int(np.sum(fixed == keeps)),
            "cte_agrees": int(np.sum(cte_ok == keeps)),
            "lap_mean_1.85s_agrees": int(np.sum((lm <= tol_185) == keeps)),
            "lap_mean_best_agrees": best[0],
            "lap_mean_best_t_cl_s": linear_t_cl(best[1], params) if best[1] else None,
            "certified_below_class_worst": len(below), "certified_below_class_worst_points": below,
            "certified_within_1.25x": int(np.sum(cert <= 1.25 * worst)),
            "falsifier_above_sweep_laps": int(np.sum(fz_worst > swept_worst + 1e-9)),
            "falsifier_below_sweep_laps": int(np.sum(fz_worst < swept_worst - 1e-9)),
            "falsifier_alone_leaves_lane": [m for m, a, b in zip(name, fz_fails, swept_pass) if a and b],
            "class_worst_m": {m: float(w) for m, w in zip(name, worst)}}


__all__ = ["SWEEP", "against_falsifier", "falsify_point", "points", "run_falsify_sweep", "run_sweep", "summarise",
           "sweep_point", "sweep_record"]
