"""The built-in lane-keeping world: ``world build``, ``world calibrate``, ``world drive``,
``world falsify``, ``world contract`` and ``world strengths``."""
from __future__ import annotations

import time
from pathlib import Path

from .common import _guard, _log


def _case_args(p) -> None:
    """The study, the student and the condition of a command that drives one case."""
    p.add_argument("name", help="a world study name (highway, arterial) or a .toml path")
    p.add_argument("--student", dest="model", required=True, help="the student that drives (a student name of the study)")
    p.add_argument("--condition", required=True, help="the condition blended in (fog, night, low_sun)")


def add_parsers(sub) -> None:
    """world build, calibrate, drive, strengths."""
    w = sub.add_parser("world", help="the built-in lane-keeping world")
    wsub = w.add_subparsers(dest="world_command", required=True)
    wb = wsub.add_parser("build", help="build a world study (renders, trains, drives, captures)")
    wb.add_argument("name", help="a study name from studies/ (highway, arterial) or a .toml path")
    wb.add_argument("--into", help="also copy the built study here (studies/NAME refreshes the copy that ships)")
    wb.add_argument("--quiet", action="store_true")
    wc = wsub.add_parser("calibrate", help="the smallest constant steering bias that leaves the lane, "
                                           "and the T_cl it implies under each tolerance model")
    wc.add_argument("name", help="a world study name (highway, arterial) or a .toml path")
    wc.add_argument("--which", default="expert",
                    help="comma-separated policies: expert and/or student names, or 'all' "
                         "(default expert; a student takes minutes: it renders a crop per tick)")
    wc.add_argument("--condition", default="clear", help="the condition students drive in (default clear)")
    wc.add_argument("--precision", type=float, default=1e-4,
                    help="bisection width on the bias, at least 1e-9 (default 1e-4)")
    wc.add_argument("--out", help="write the JSON record (with provenance) here")
    wc.add_argument("--quiet", action="store_true")
    wd = wsub.add_parser("drive", help="drive a student round the study's laps through a disturbance "
                                       "strength profile (a constant, a certify witness or a CSV)")
    _case_args(wd)
    wd.add_argument("--profile", required=True,
                    help="the strength s along the route: a number in [0, 1], RESULT.json:MODEL/CONDITION:CLASS"
                         "[:lo|:hi] (a certify witness, worse side by default) or a CSV 'station,s'")
    wd.add_argument("--physical", action="store_true",
                    help="render the condition's physical parameter at strength s instead of blending "
                         "(1 - s) * clear + s * cond pixels")
    wd.add_argument("--trust-edited", action="store_true",
                    help="read a result file that does not verify against its digest")
    wd.add_argument("--out", help="write the JSON record (with provenance) here")
    wd.add_argument("--quiet", action="store_true")
    wf = wsub.add_parser("falsify", help="search a profile class in the world itself: the worst lap a beam "
                         "search over per-tick strengths finds (a search, not a proof)")
    _case_args(wf)
    wf.add_argument("--profiles", default="circle,square,triangle",
                    help="comma-separated profile classes (circle, square, triangle, rate:R, segments:K, "
                         "onset, clearing, monotone; default circle,square,triangle)")
    wf.add_argument("--beam", type=int, default=8, help="partial laps kept per decision (default 8)")
    wf.add_argument("--every", type=int, help="ticks between decisions (default: ticks per captured pose)")
    wf.add_argument("--levels", default="0,1", help="the strengths a decision branches over (default 0,1)")
    wf.add_argument("--to", help="write each class's worst profile into this folder as CLASS.csv "
                    "(drive it again with world drive --profile FILE.csv)")
    wf.add_argument("--out", help="write the JSON record (with provenance) here")
    wf.add_argument("--quiet", action="store_true")
    wk = wsub.add_parser("contract", help="the lane certificate under a perception contract: a tube round "
                         "each direction's nominal lap, checked against the falsifier's laps")
    _case_args(wk)
    wk.add_argument("--pieces", type=int, default=8, help="pieces of [0, 1] per tick (default 8)")
    wk.add_argument("--box", default="0.03,0.15,0.10",
                    help="the contract's initial box: lateral m, heading deg, longitudinal m (default 0.03,0.15,0.10)")
    wk.add_argument("--fresh", type=int, default=8, help="fresh random renders per tick checked (default 8)")
    wk.add_argument("--d-poses", type=int, default=2, help="sample poses per tick bounding D (default 2)")
    wk.add_argument("--rounds", type=int, default=3, help="fits of the box's fixed point (default 3)")
    wk.add_argument("--beam", type=int, default=2, help="the falsifier's beam (default 2; 0: do not drive)")
    wk.add_argument("--every", type=int, help="the falsifier's ticks between decisions (default: per pose)")
    wk.add_argument("--out", help="write the JSON record (with provenance) here")
    wk.add_argument("--quiet", action="store_true")
    ws = wsub.add_parser("strengths", help="a sweep of condition strength: the lap-mean and the CTE "
                                           "verdicts against driven laps, with agreement counts")
    ws.add_argument("name", help="a world study name (highway, arterial) or a .toml path")
    ws.add_argument("--students", help="comma-separated student names (default all)")
    ws.add_argument("--conditions", help="comma-separated condition kinds (default fog,low_sun,night)")
    ws.add_argument("--cte-pieces", type=int, default=4, help="pieces of [0, 1] per tick (default 4)")
    ws.add_argument("--lap-pieces", type=int, default=4, help="pieces per captured pose (default 4)")
    ws.add_argument("--refine-rounds", type=int, default=4,
                    help="rounds of targeted refinement of the CTE bound, until the verdict is decided (default 4)")
    ws.add_argument("--workers", type=int, default=1, help="processes, one thread each (default 1)")
    ws.add_argument("--falsify-beam", type=int,
                    help="run the falsifier at every point instead (the triangle class from each direction's "
                         "centre start, this beam), the reference a CTE certificate is judged against")
    ws.add_argument("--falsify-every", type=int, help="the falsifier's ticks between decisions (default: per pose)")
    ws.add_argument("--against", help="with --falsify-beam: a strength sweep record (world strengths --out, or "
                    "docs/measurements/cte-strength-sweep.json) whose verdicts are judged against the falsifier")
    ws.add_argument("--trust-edited", action="store_true",
                    help="read an --against record that has no integrity digest (assembled by hand)")
    ws.add_argument("--out", help="write the JSON record (with provenance) here")
    ws.add_argument("--quiet", action="store_true")
    w.set_defaults(func=cmd_world)


def cmd_world(args) -> int:
    from ..study.studies import build_study, load_study

    config = load_study(args.name)
    if config.kind != "world":
        raise ValueError(f"study {args.name!r} is not a world study")
    if args.world_command == "calibrate":
        return _calibrate(config, args)
    if args.world_command == "drive":
        return _drive(config, args)
    if args.world_command == "strengths":
        return _strengths(config, args)
    if args.world_command == "falsify":
        return _falsify(config, args)
    if args.world_command == "contract":
        return _contract(config, args)
    t0 = time.perf_counter()
    built = build_study(config, log=_log(args) or (lambda m: None),
                        into=Path(args.into) if args.into else None)
    print(f"study {config.name} built in {built.folder} ({time.perf_counter() - t0:.0f} s this run)")
    from ..core.names import safe_text
    from ..report.tables import FEET, LAP_WORDS
    from ..results.sections import ClosedLoopRecord

    for key, c in built.closed_loop["cases"].items():
        lap = ClosedLoopRecord.from_dict(c, f"{built.folder}: closedloop.json: {key}")
        word = LAP_WORDS.get(lap.verdict) or ("PASS" if lap.passed else "FAIL")
        worst = f"{lap.worst_cte_m:.3f} m ({lap.worst_cte_m / FEET:.2f} ft)"
        print(f"  {safe_text(key):32s} {word}  worst |CTE| {worst}" + ("" if lap.passed else ", left the lane"))
    return 0


def _calibrate(config, args) -> int:
    from ..core.provenance import provenance
    from ..core.storage import write_json
    from ..study.studies import build_study
    from ..closedloop.calibrate import calibrate_study, check_precision

    check_precision(args.precision, "--precision")  # before the build
    which = None if args.which == "all" else [w.strip() for w in args.which.split(",") if w.strip()]
    if which == []:  # before the build too
        raise ValueError(f"--which {args.which!r} names no policy (expert, a student's name, or all)")
    log = _log(args) or (lambda m: None)
    built = build_study(config, log=log)
    rec = calibrate_study(built, which, log=log, condition=args.condition, tol=args.precision)
    print(f"T_cl calibration on {config.name} ({rec['route']} {'+'.join(rec['directions'])}, {rec['route_length_m']:.0f} m a loop, "
          f"budget {rec['budget_m']:.3f} m, {len(rec['offsets']) * len(rec['directions'])} laps per bias)")
    for name, p in rec["policies"].items():
        for sign, r in p.get("signs", {}).items():
            if r.get("status") != "found":
                print(f"  {name:16s} {sign}  {r.get('status')}: {r.get('note', '')}")
                continue
            t = "  ".join(f"{m} {v['t_cl_s']:.3f} s" if v.get("t_cl_s") is not None else f"{m} n/a"
                          for m, v in r["t_cl"].items())
            print(f"  {name:16s} {sign}  b_crit {r['b_crit']:.5f}  implied T_cl: {t}")
        if not p.get("passes_at_zero", True):
            print(f"  {name:16s} {p.get('note', 'fails without a bias')}")
    if args.out:
        inputs = {"study": {"name": config.name, "digest": rec.get("digest")},
                  "students": {k: v.get("sha256") for k, v in rec["policies"].items() if v.get("kind") == "student"}}
        params = {k: rec[k] for k in ("route", "offsets", "params", "lane_width_m", "budget_m", "tol", "condition")}
        write_json(args.out, {"what": "sensopt T_cl calibration: the bias that leaves the lane",
                              "calibration": rec, "provenance": provenance(inputs, params)})
        print(f"wrote {args.out}")
    return 0


def _strengths(config, args) -> int:
    from ..core.storage import write_json
    from ..study.studies import build_study, cache_root
    from ..closedloop.strengths import SWEEP, run_sweep, sweep_record

    alone = [f for f, v in (("--against", args.against), ("--falsify-every", args.falsify_every)) if v is not None]
    if alone and args.falsify_beam is None:  # the falsifier's flags, without the falsifier
        raise ValueError(f"{' and '.join(alone)} {'go' if len(alone) > 1 else 'goes'} with --falsify-beam "
                         "(the falsifier sweep); add it, or leave them out")
    log = _log(args)
    built = build_study(config, log=log or (lambda m: None))
    students = [s.strip() for s in args.students.split(",")] if args.students else None
    names = [s for s, _, _ in built.students]
    if students and set(students) - set(names):
        raise ValueError(f"--students: study {config.name} has {', '.join(names)}")
    conditions = [c.strip() for c in args.conditions.split(",")] if args.conditions else None
    if conditions and set(conditions) - set(SWEEP):
        raise ValueError(f"--conditions: choose from {', '.join(SWEEP)}")
    for flag, v in (("--cte-pieces", args.cte_pieces), ("--lap-pieces", args.lap_pieces), ("--workers", args.workers)):
        if v < 1:
            raise ValueError(f"{flag} must be at least 1, got {v}")
    if args.refine_rounds < 0:
        raise ValueError(f"--refine-rounds must be at least 0, got {args.refine_rounds}")
    opts = {"cte_pieces": args.cte_pieces, "lap_pieces": args.lap_pieces, "refine_rounds": args.refine_rounds}
    if args.falsify_beam is not None:
        return _falsify_sweep(built, students, conditions, args, log)
    res = run_sweep(built, students, conditions, cache_root() / "cte", args.workers, log, **opts)
    sm = res["summary"]
    print(f"{config.name}: {sm['points']} points, {sm['driven_pass']} drive clean")
    print(f"  CTE verdict agrees with the driven laps at {sm['cte_agrees']} of {sm['points']}")
    print(f"  lap mean at its best single T_cl ({sm['lap_mean_best_t_cl_s'] or float('nan'):.2f} s) agrees at "
          f"{sm['lap_mean_best_agrees']}; at 1.85 s at {sm['lap_mean_1.85s_agrees']}")
    print(f"  certified worst CTE below the driven worst CTE at {sm['certified_below_driven']} points"
          + (f": {', '.join(sm['certified_below_driven_points'])}" if sm["certified_below_driven"] else ""))
    if args.out:
        write_json(args.out, sweep_record(built, res, students, **opts))
        print(f"wrote {args.out}")
    return 0


def _drive(config, args) -> int:
    from ..core.storage import write_json
    from ..study.studies import build_study
    from ..closedloop.drive import (check_condition, check_student, drive_profile, drive_record, format_drive,
                                    parse_profile_spec)

    check_student(config, args.model)  # before any build
    check_condition(args.condition)
    log = _log(args) or (lambda m: None)
    built = build_study(config, log=log)
    profile = parse_profile_spec(args.profile, built, trust_edited=args.trust_edited)
    result = drive_profile(built, args.model, args.condition, profile, physical=args.physical, log=log)
    print(format_drive(result))
    if args.out:
        write_json(args.out, drive_record(built, result, args.profile, args.trust_edited))
        print(f"wrote {args.out}")
    return 0


def _falsify(config, args) -> int:
    from ..core.storage import write_json, write_text
    from ..criterion.profile import parse_profile
    from ..study.studies import build_study
    from ..closedloop.drive import check_condition, check_student
    from ..closedloop.falsify import SEARCHED, FalsifyOptions, falsify_case, profile_csv
    check_student(config, args.model)  # before any build
    check_condition(args.condition)
    try:
        levels = tuple(float(v) for v in args.levels.split(","))
    except ValueError:
        raise ValueError(f"--levels: comma-separated strengths in [0, 1], got {args.levels!r}") from None
    options = FalsifyOptions(beam=args.beam, levels=levels, every=args.every)
    classes = list(dict.fromkeys(c.strip() for c in args.profiles.split(",") if c.strip()))
    if not classes:  # never the default classes in silence
        raise ValueError(f"--profiles {args.profiles!r} names no profile class (leave it out for "
                         "circle,square,triangle)")
    for c in classes:
        cls = parse_profile(c)
        if cls.window is not None or cls.kind not in SEARCHED:
            raise ValueError(f"--profiles: the falsifier searches whole-lap classes ({', '.join(SEARCHED)}), not {c}")
    files = {c: Path(args.to) / (c.replace(":", "_") + ".csv") for c in classes} if args.to else {}
    _guard(args, outputs=[(f"the {c} profile", f, False) for c, f in files.items()])
    log = _log(args) or (lambda m: None)
    built = build_study(config, log=log)
    rec = falsify_case(built, args.model, args.condition, classes, options, log=log)
    budget = rec["budget_m"]
    print(f"{rec['student']} in {rec['condition']} on {config.name}: worst |CTE| a beam search found per class "
          f"(beam {options.beam}, levels {','.join(f'{v:g}' for v in options.levels)}, a decision every "
          f"{rec['provenance']['parameters']['options']['every']} ticks); budget {budget:.3f} m. "
          "A search: a lower bound on the class's worst, not a proof.")
    for c, r in rec["classes"].items():
        const = ", ".join(f"s = {k}: {max(s['constant_worst_cte_m'].get(k, 0.0) for s in r['starts']):.3f} m"
                          for k in r["constant_worst_cte_m"])
        word = "LEAVES THE LANE" if r["leaves_lane"] else "keeps the lane"
        print(f"  {c:14s} {r['worst_cte_m']:.3f} m  {word}  ({r['direction']}, {r['offset']['lateral_m']:+.2f} m; "
              f"one strength: {const or '-'})")
    if files:
        Path(args.to).mkdir(parents=True, exist_ok=True)
        tour = built.config.spec.tour
        for c, f in files.items():
            r = rec["classes"][c]
            write_text(f, profile_csv(tour, r["direction"], r["station_m"], r["s"]))
            rec["classes"][c]["profile_csv"] = str(f)
        print(f"wrote {len(files)} profiles to {args.to}")
    if args.out:
        write_json(args.out, {"what": "sensopt world falsify: the worst laps a search of each class found",
                              **rec})
        print(f"wrote {args.out}")
    return 1 if any(rec["leaves_lane"].values()) else 0


def _contract(config, args) -> int:
    import math

    from ..core.storage import write_json
    from ..core.verdict import CERTIFIED, VIOLATED
    from ..study.studies import build_study, cache_root
    from ..closedloop.contract import ContractOptions, contract_case
    from ..closedloop.drive import check_condition, check_student
    from ..closedloop.falsify import FalsifyOptions

    check_student(config, args.model)  # before any build
    check_condition(args.condition)
    try:
        e, psi, lon = (float(v) for v in args.box.split(","))
    except ValueError:
        raise ValueError(f"--box: three numbers, lateral m, heading deg, longitudinal m; got {args.box!r}") from None
    options = ContractOptions(box=(e, math.radians(psi), lon), fresh=args.fresh, d_poses=args.d_poses,
                              rounds=args.rounds)
    if args.pieces < 1:
        raise ValueError(f"--pieces must be at least 1, got {args.pieces}")
    if args.beam < 0:
        raise ValueError(f"--beam must be at least 0 (0: do not drive), got {args.beam}")
    if args.beam == 0 and args.every is not None:
        raise ValueError("--every is the falsifier's, and --beam 0 does not drive it: leave one out")
    fopts = FalsifyOptions(beam=args.beam, every=args.every) if args.beam else None
    log = _log(args) or (lambda m: None)
    built = build_study(config, log=log)
    rec = contract_case(built, args.model, args.condition, options, args.pieces, falsify_options=fopts, log=log,
                        parts=cache_root() / "contract")
    print(f"{rec['student']} in {rec['condition']} on {config.name}, triangle class (any strength per pose); "
          f"budget {rec['budget_m']:.3f} m")
    for d in rec["directions"]:
        ev = d["evidence"]
        drv = d.get("driven", {})
        fz = drv.get("triangle", {}).get("worst_cte_m")
        print(f"  {d['direction']:8s} {d['verdict'].upper()}: {d['why']}")
        print(f"           certified {d['certified_worst_cte_m']:.3f} m (model only {d['model_only_m']:.3f} m, "
              f"plant remainder {d['remainder_m']:.1e} m), modelled witness {d['exhibited_worst_cte_m']:.3f} m, "
              f"falsified (driven) {'-' if fz is None else f'{fz:.3f} m'}")
        print(f"           contract: {ev['renders_per_tick']} renders per tick, largest residual "
              f"{ev['largest_residual']:.2e}, box up to {ev['box_max']['e_m']:.3f} m / {ev['box_max']['psi_deg']:.3f} deg"
              f" / {ev['box_max']['l_m']:.3f} m ({d['box_rounds']} fits); tube inside its boxes: {d['inside_boxes']}; "
              f"driven ticks breaking it: {d.get('contract_violations', '-')}")
    print(f"{rec['verdict'].upper()}: {rec['words']}")
    if args.out:
        write_json(args.out, {**rec, "what": "sensopt world contract: " + rec["what"]})
        print(f"wrote {args.out}")
    return {CERTIFIED: 0, VIOLATED: 1}.get(rec["verdict"], 3)


def _falsify_sweep(built, students, conditions, args, log) -> int:
    from ..core.provenance import file_sha256, provenance
    from ..core.storage import read_json, write_json
    from ..study.studies import cache_root
    from ..closedloop.falsify import FalsifyOptions
    from ..closedloop.strengths import against_falsifier, run_falsify_sweep

    options = FalsifyOptions(beam=args.falsify_beam, every=args.falsify_every)
    against = None
    if args.against:
        rec = read_json(args.against, what="strength sweep record", trust_edited=args.trust_edited)
        against = rec.get(built.config.name, rec) if "points" not in rec else rec
        if not isinstance(against, dict) or not isinstance(against.get("points"), list):
            raise ValueError(f"--against {args.against}: no strength sweep points of study {built.config.name}")
    recs = run_falsify_sweep(built, students, conditions, cache_root() / "falsify", args.workers, log, options)
    n_out = sum(r["leaves_lane"] for r in recs)
    print(f"{built.config.name}: {len(recs)} points searched (triangle class, beam {options.beam}); "
          f"the falsifier drove {n_out} out of the lane. A search: a lower bound on each class's worst.")
    summary = None
    if against is not None:
        summary = against_falsifier(against["points"], recs, built.config.spec.params)
        s = summary
        print(f"  against {args.against} ({s['points']} points in common): the class (the falsifier's lap and the "
              f"sweep's driven laps) keeps the lane at {s['class_keeps_lane']}; the falsifier's lap alone at "
              f"{s['falsifier_keeps_lane']}, the sweep's laps at {s['sweep_laps_keep_lane']}, fixed-strength laps at "
              f"{s['fixed_strength_keeps_lane']}")
        print(f"  agreement with the class verdict: CTE {s['cte_agrees']}, lap mean at 1.85 s "
              f"{s['lap_mean_1.85s_agrees']}, lap mean at its best T_cl ({s['lap_mean_best_t_cl_s'] or float('nan'):.2f} s) "
              f"{s['lap_mean_best_agrees']}, fixed-strength laps {s['fixed_strength_agrees_with_class']}")
        print(f"  certified worst CTE below the class worst at {s['certified_below_class_worst']} points; within "
              f"1.25x of it at {s['certified_within_1.25x']}; the falsifier drove worse than the sweep's laps at "
              f"{s['falsifier_above_sweep_laps']} (less at {s['falsifier_below_sweep_laps']}); it alone left the lane at "
              f"{len(s['falsifier_alone_leaves_lane'])}")
    if args.out:
        manifest = built.manifest or {}
        inputs = {"study": {"name": built.config.name, "digest": manifest.get("digest")},
                  "students": {s: manifest.get("files", {}).get(f"{s}.pt") for s in (students or [x for x, _, _ in built.students])}}
        if args.against:
            inputs["against"] = {"path": args.against, "sha256": file_sha256(args.against),
                                 "trust_edited": bool(args.trust_edited)}
        write_json(args.out, {"what": "sensopt strength sweep: the falsifier's worst lap per point", "points": recs,
                              "against": summary,
                              "provenance": provenance(inputs, {"falsify": {"beam": options.beam, "levels": list(options.levels),
                                                                            "every": options.every},
                                                                "class": "triangle", "start": "centre line",
                                                                "loop": built.config.spec.loop.as_dict()})})
        print(f"wrote {args.out}")
    return 0
