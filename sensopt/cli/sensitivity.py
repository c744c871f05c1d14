"""Commands that move the verdicts of a certificate with the tolerance inputs, without
certifying again: ``window`` (T_cl), ``sweep`` (a grid) and ``whatif`` (new inputs)."""
from __future__ import annotations

import argparse

import numpy as np

from .common import _guard, _log, _write_record
from .results import _source_file


VEHICLE_HELP = ("a vehicle preset (tesla_model_3, compact_car, suv, delivery_van); its geometry "
                "and dynamics replace the defaults")


def _source_args(p: argparse.ArgumentParser, vehicle_help: str = VEHICLE_HELP) -> None:
    p.add_argument("source", help="a sensopt result JSON, a CSV 'case,lo,hi[,truth]' of certified "
                                  "bounds (steering units), or a study name (certified first, as demo does)")
    p.add_argument("--profile-class", dest="profile_class", default=None,
                   help="the profile class whose bounds are read from a result (default triangle; "
                        "a CSV of bounds has no classes)")
    p.add_argument("--vehicle", default=None, help=vehicle_help)
    p.add_argument("--out", help="write the JSON record (with provenance) here")
    p.add_argument("--trust-edited", action="store_true",
                   help="read a result JSON even when it does not match its integrity digest "
                        "(edited by hand, or written by an older sensopt)")
    p.add_argument("--quiet", action="store_true")


def _override_args(p: argparse.ArgumentParser, title: str = "inputs (each defaults to the result's own, "
                                                                 "or the vehicle preset's)") -> None:
    g = p.add_argument_group(title)
    g.add_argument("--wheelbase", type=float, help="m")
    g.add_argument("--vehicle-width", type=float, help="m, mirrors included")
    g.add_argument("--lane-width", type=float, help="m")
    g.add_argument("--speed", type=float, help="m/s")
    g.add_argument("--t-cl", type=float, help="closed-loop reaction horizon, s")
    g.add_argument("--delta-max-deg", type=float, help="steering limit, deg")


def add_parsers(sub) -> None:
    """window, sweep, whatif."""
    from ..vehicle.defaults import TOLERANCE_MODELS as MODELS

    models = ",".join(MODELS)
    w = sub.add_parser("window", help="T_cl robustness window: where every verdict equals the truth")
    _source_args(w)
    _override_args(w)
    w.add_argument("--tolerance-models", dest="models", default=models, help=f"tolerance models (default {models})")
    s = sub.add_parser("sweep", help="tol and every verdict on a grid of inputs (CSV, figure)")
    _source_args(s)
    _override_args(s)
    s.add_argument("--grid", action="append", required=True, metavar="PARAM=START:STOP:N",
                   help="a parameter grid, e.g. t_cl=0.5:3:26 or speed=5,10,20 (repeat for more)")
    s.add_argument("--tolerance-model", dest="model", default="linear",
                   help=f"tolerance model: {models} (default linear)")
    s.add_argument("--csv", help="write one row per grid point here")
    s.add_argument("--plot", help="write a figure of tol and each verdict here (needs matplotlib): contours "
                                  "over the first two grid parameters of two values or more, or lines along "
                                  "one; the file type from its suffix (.png, .pdf, .svg)")
    f = sub.add_parser("whatif", help="every case's verdict under a baseline and alternatives side by side "
                                      "(tol, its change, the verdicts; --drive: the laps driven again)",
                       description="e.g. sensopt whatif result.json --baseline tesla_model_3 --vs delivery_van "
                                   "--vs speed=25mph --vs suv,t_cl=2.2. A CHANGE is a vehicle preset and/or "
                                   "PARAM=VALUE items, comma-separated: wheelbase, vehicle_width, lane_width "
                                   "(m, mm, ft), speed (m/s, mph, km/h), t_cl (s, ms), delta_max_deg (deg); "
                                   "a bare number is in the first unit.")
    _source_args(f, "the old single-change form: with the flags below, one alternative against the result's "
                    "inputs (the same as --vs vehicle=NAME,...); not with --vs or --baseline")
    _override_args(f, "the old single-change form (one alternative; the same as --vs PARAM=VALUE,...)")
    f.add_argument("--baseline", metavar="CHANGE",
                   help="the baseline: the result's recorded inputs with this change (default: them unchanged)")
    f.add_argument("--vs", action="append", metavar="CHANGE", default=[],
                   help="an alternative, applied to the baseline (repeat for more), e.g. delivery_van, "
                        "speed=25mph, lane_width=3.2, suv,t_cl=2.2")
    f.add_argument("--tolerance-model", dest="model", default="linear",
                   help=f"tolerance model: {models} (default linear)")
    f.add_argument("--no-limits", dest="limits", action="store_false",
                   help="leave out each case's highest certified speed and longest certified T_cl per column "
                        "(under the dynamic model they take several seconds a column)")
    d = f.add_argument_group("--drive: the laps driven again on each column's vehicle and at its speed")
    d.add_argument("--drive", action="store_true",
                   help="re-drive each case's student round its world study's laps on every column's vehicle "
                        "and speed, and report the worst |CTE| against the lane budget")
    d.add_argument("--study", help="the world study to drive (default: the one the result names)")
    d.add_argument("--student", help="the student that drives every case (default: each case's model, "
                                     "when it is a student of the study)")
    d.add_argument("--drive-profile", dest="drive_profile", default="1",
                   help="the strength s along the route: a number in [0, 1] (default 1, the rendered "
                        "condition) or 'witness' (the case's witness of --profile-class, worse side)")
    d.add_argument("--case", dest="cases", action="append", default=[], metavar="MODEL/CONDITION",
                   help="drive only this case (repeat for more; default every case)")
    w.set_defaults(func=cmd_window)
    s.set_defaults(func=cmd_sweep)
    f.set_defaults(func=cmd_whatif)


def _sensitivity_inputs(args):
    """(cases, nominal inputs, provenance inputs) from a result file, a CSV or a study."""
    from ..core.provenance import file_sha256
    from ..sensitivity import read_source
    from ..vehicle.inputs import ToleranceInputs

    src = _source_file(args.source, args.quiet)
    _guard(args, [("the source", src)])  # a study's certificate, found or made just now
    if args.profile_class is not None and _is_csv(src):
        raise ValueError(f"--profile-class {args.profile_class}: {src} is a CSV of bounds, which has no "
                         "profile classes; leave --profile-class out")
    args.profile_class = args.profile_class or "triangle"
    cases, recorded = read_source(src, args.profile_class, trust_edited=args.trust_edited)
    nominal = recorded or ToleranceInputs()
    if args.vehicle:
        from ..vehicle import get_vehicle

        v = get_vehicle(args.vehicle)
        nominal = v.inputs(nominal.lane_width, nominal.speed, nominal.t_cl)
    return cases, nominal, {"cases": {"path": str(src), "sha256": file_sha256(src),
                                      "profile_class": args.profile_class}}


#: the tolerance inputs a flag overrides (argparse dests, ToleranceInputs fields)
_OVERRIDES = ("wheelbase", "vehicle_width", "lane_width", "speed", "t_cl", "delta_max_deg")


def _is_csv(path) -> bool:
    """A source read as a CSV of bounds (as sensitivity.read_source decides): not .json and
    not a JSON object."""
    from pathlib import Path

    path = Path(path)
    if path.suffix.lower() in (".json", ".csv"):
        return path.suffix.lower() == ".csv"
    try:
        with open(path, "rb") as f:
            return not f.read(4096).lstrip().startswith(b"{")
    except OSError:
        return False


def _overridden(nominal, args):
    from dataclasses import replace

    changes = {k: getattr(args, k) for k in _OVERRIDES if getattr(args, k) is not None}
    return replace(nominal, **changes), changes


def cmd_window(args) -> int:
    from ..sensitivity import tcl_window

    models = list(dict.fromkeys(m.strip() for m in args.models.split(",") if m.strip()))
    if not models:  # never the default models in silence
        raise ValueError(f"--tolerance-models {args.models!r} names no tolerance model; leave it out for all of them")
    for m in models:
        _check_model(m, "--tolerance-models")
    cases, nominal, inputs = _sensitivity_inputs(args)
    base, changes = _overridden(nominal, args)
    out = {}
    for model in models:
        w = tcl_window(cases, nominal_tcl=base.t_cl, inputs=base, model=model, vehicle=args.vehicle)
        print(w.format())
        print()
        out[model] = w.as_dict()
    margins = _cte_margins(inputs["cases"]["path"], args)
    record = {"windows": out}
    if margins:
        record["cte_margins"] = margins
    _write_record(args, "sensopt T_cl robustness windows per tolerance model", record,
                  inputs, {"tolerance_inputs": base.as_dict(), "vehicle": args.vehicle,
                           "models": models, "profile_class": args.profile_class})
    return 0


def _cte_margins(path, args) -> list:
    """The CTE criterion's "window" of a result that has one: no T_cl, a margin in metres."""
    from ..core.names import safe_text
    from ..results.records import ResultError, read_result

    try:
        result = read_result(path, trust_edited=args.trust_edited)
    except ResultError:  # a CSV of bounds, say: it has no CTE records
        return []
    rows = [(c, c.cte) for c in result.cases if c.cte is not None]
    if not rows:
        return []
    print("CTE criterion (no T_cl): margin = budget - certified worst |CTE|, per case")
    out = []
    for c, k in rows:
        print(f"  {safe_text(c.model)}/{safe_text(c.condition)}: {safe_text(k.verdict)}, margin "
              f"{k.margin_m:+.3f} m (certified worst {k.certified_worst_cte_m:.3f} m, "
              f"budget {k.budget_m:.3f} m)")
        out.append({"case": c.name, "verdict": k.verdict, "margin_m": k.margin_m,
                    "certified_worst_cte_m": k.certified_worst_cte_m, "budget_m": k.budget_m})
    print()
    return out


def _check_model(name: str, flag: str = "--tolerance-model") -> None:
    from ..vehicle.defaults import TOLERANCE_MODELS as MODELS

    if name not in MODELS:
        raise ValueError(f"{flag} {name!r}: not a tolerance model; choose one of {', '.join(MODELS)}")


def _grid(spec: str):
    """(parameter, values) of one --grid; N is checked against the sweep's point cap before
    the values are made (a grid of 4e9 points is one line, not 32 GB)."""
    from ..sensitivity import MAX_SWEEP_POINTS

    name, sep, values = spec.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not values:
        raise ValueError(f"--grid {spec!r}: use PARAM=START:STOP:N or PARAM=v1,v2,...")
    try:
        if ":" in values:
            a, b, n = values.split(":")
            n = int(n)
            if n < 2:
                raise ValueError
            if n > MAX_SWEEP_POINTS:
                raise ValueError(f"--grid {spec!r}: {n} values, more than the {MAX_SWEEP_POINTS} "
                                 "points a sweep evaluates")
            return name, np.linspace(float(a), float(b), n)
        return name, np.array([float(v) for v in values.split(",")])
    except ValueError as exc:
        if str(exc).startswith("--grid"):
            raise
        raise ValueError(f"--grid {spec!r}: use PARAM=START:STOP:N (N >= 2) or PARAM=v1,v2,...") from None


def cmd_sweep(args) -> int:
    from ..core.names import safe_text
    from ..sensitivity import plot_sweep, sweep

    _check_model(args.model)
    from ..sensitivity import require_sweep

    grids = {}
    for name, values in map(_grid, args.grid):
        if name in grids:
            raise ValueError(f"--grid {name} is given twice; give each parameter one grid")
        grids[name] = values
        require_sweep({k: len(v) for k, v in grids.items()})  # the product, before the next grid
    for name in grids:  # a flag the grid replaces at every point would change nothing
        if name in _OVERRIDES and getattr(args, name, None) is not None:
            raise ValueError(f"--{name.replace('_', '-')} and --grid {name}=... both set {name}; the grid "
                             "replaces the flag at every point: give one of them")
    if args.plot:  # a figure that cannot be drawn is refused before any work
        from ..sensitivity import check_plot

        check_plot(grids, args.plot)
    cases, nominal, inputs = _sensitivity_inputs(args)
    base, _ = _overridden(nominal, args)
    res = sweep(cases, base, grids, model=args.model, vehicle=args.vehicle)
    shape = "x".join(str(len(v)) for v in grids.values())
    tol = np.asarray(res.tol, dtype=float)
    print(f"sweep over {', '.join(grids)} ({shape} points, model {args.model}): "
          f"tol from {np.nanmin(tol):.6g} to {np.nanmax(tol):.6g}")
    for name, v in res.verdicts.items():
        vals, counts = np.unique(np.asarray(v), return_counts=True)
        print(f"  {safe_text(name):32s} " + ", ".join(f"{a} {c}" for a, c in zip(vals, counts)))
    if args.csv:
        res.to_csv(args.csv)
        print(f"wrote {args.csv}")
    if args.plot:
        plot_sweep(res, args.plot)
        print(f"wrote {args.plot}")
    _write_record(args, "sensopt sweep: tol and every verdict on a grid of inputs", {"sweep": res.as_dict()},
                  inputs, {"tolerance_inputs": base.as_dict(), "vehicle": args.vehicle,
                           "model": args.model, "grids": {k: v.tolist() for k, v in grids.items()},
                           "profile_class": args.profile_class})
    return 0


OVERRIDES = ("wheelbase", "vehicle_width", "lane_width", "speed", "t_cl", "delta_max_deg")


def _whatif_changes(args):
    """(baseline, alternatives, note) from --baseline/--vs, or from the old single-change
    flags (--vehicle, --speed, ...: one alternative against the result's inputs)."""
    old = [f"--{k.replace('_', '-')}" for k in OVERRIDES if getattr(args, k) is not None]
    old = (["--vehicle"] if args.vehicle else []) + old
    if old and (args.vs or args.baseline):
        raise ValueError(f"whatif: {old[0]} is the old single-change form; with --vs or --baseline give every "
                         f"change as a CHANGE, e.g. --vs {_old_spec(args)}")
    if old:
        spec = _old_spec(args)
        return None, [spec], f"{' '.join(old)} read as --vs {spec} (one alternative against the result's inputs)"
    return args.baseline, list(args.vs), None


def _old_spec(args) -> str:
    items = [f"vehicle={args.vehicle}"] if args.vehicle else []
    items += [f"{k}={getattr(args, k):g}" for k in OVERRIDES if getattr(args, k) is not None]
    return ",".join(items) or "speed=25mph"


def cmd_whatif(args) -> int:
    from ..core.provenance import file_sha256
    from ..sensitivity import read_source
    from ..sensitivity.whatif import compare

    _check_model(args.model)
    baseline, alternatives, note = _whatif_changes(args)
    if args.drive:
        _check_drive_profile(args.drive_profile, args.source)
    elif args.study or args.student or args.cases or args.drive_profile != "1":
        flag = next(f for f, v in (("--study", args.study), ("--student", args.student),
                                   ("--case", args.cases), ("--drive-profile", True)) if v)
        raise ValueError(f"whatif: {flag} is for --drive (the laps driven again); add --drive or leave it out")
    src = _source_file(args.source, args.quiet)
    _guard(args, [("the source", src)])
    if args.profile_class is not None and _is_csv(src):
        raise ValueError(f"--profile-class {args.profile_class}: {src} is a CSV of bounds, which has no "
                         "profile classes; leave --profile-class out")
    args.profile_class = args.profile_class or "triangle"
    cases, recorded = read_source(src, args.profile_class, trust_edited=args.trust_edited)
    res = compare(cases, recorded, alternatives, baseline, model=args.model, source=str(src), limits=args.limits)
    if note:
        res.notes.append(note)
    if res.alternatives and _has_cte(src, args):
        res.notes.append("the result's CTE criterion (certified on the validated model of the study's own vehicle "
                         "and speed) is not re-derived for the alternatives: its closed-loop model changes with "
                         "them (certify --cte again; --drive shows the laps)")
    if not res.alternatives:
        res.notes.append("no alternative given: only the baseline is shown (compare with --vs CHANGE, "
                         "e.g. --vs delivery_van or --vs speed=25mph)")
    record = {"whatif": res.as_dict()}
    inputs = {"cases": {"path": str(src), "sha256": file_sha256(src), "profile_class": args.profile_class}}
    text = res.format()
    if args.drive:
        drives, study = _whatif_drives(res, src, args)
        record["driven"] = drives
        inputs["study"] = study
        text += "\n\n" + _format_drives(res, drives)
    print(text)
    _write_record(args, "sensopt what-if: every verdict under a baseline and alternatives side by side",
                  record, inputs,
                  {"recorded_inputs": None if recorded is None else recorded.as_dict(),
                   "baseline": baseline, "alternatives": alternatives, "model": args.model,
                   "profile_class": args.profile_class, "limits": bool(args.limits), "drive": bool(args.drive),
                   "drive_profile": args.drive_profile if args.drive else None,
                   "study": args.study, "student": args.student, "drive_cases": args.cases or None})
    return 0


def _has_cte(path, args) -> bool:
    from ..results.records import ResultError, read_result

    try:
        return any(c.cte is not None for c in read_result(path, trust_edited=args.trust_edited).cases)
    except ResultError:  # a CSV of bounds
        return False


def _check_drive_profile(text: str, source: str) -> None:
    if text.strip().lower() == "witness":
        if str(source).lower().endswith(".csv"):
            raise ValueError(f"--drive-profile witness: {source} is a CSV of bounds, which holds no witness; "
                             "give a result JSON or a strength")
        return
    try:
        s = float(text)
    except ValueError:
        s = None
    if s is None or not 0.0 <= s <= 1.0:
        raise ValueError(f"--drive-profile {text!r}: give a strength in [0, 1] or 'witness'")


def _whatif_drives(res, src, args):
    """Every case driven under every column: {case: {column label: summary or {"not_driven": why}}},
    and the study's provenance. Columns that drive the same vehicle at the same speed (a T_cl
    change) share one drive; every drive is kept in $SENSOPT_CACHE/whatif for the next run."""
    from ..closedloop.drive import DriveError, check_condition, check_student
    from ..closedloop.redrive import redrive_kept, world_setup
    from ..results.records import ResultError, read_result
    from ..study.studies import build_study, cache_root, load_study

    name = args.study
    if name is None:
        try:
            name = read_result(src, trust_edited=args.trust_edited).study
        except ResultError:  # a CSV of bounds names no study
            name = None
    if not name:
        raise ValueError(f"whatif --drive: {src} names no world study; pass --study NAME")
    config = load_study(name)
    if config.kind != "world":
        raise ValueError(f"whatif --drive --study {name}: not a world study ({config.kind}); nothing to drive")
    built = build_study(config, log=_log(args))
    known = {r.name for r in res.rows}
    unknown = [c for c in args.cases if c not in known]
    if unknown:
        raise ValueError(f"whatif --case {unknown[0]!r}: no such case; cases: {', '.join(sorted(known))}")
    rows = [r for r in res.rows if not args.cases or r.name in args.cases]
    plan = []
    for r in rows:
        model, sep, condition = r.name.rpartition("/")
        if not sep:
            raise ValueError(f"whatif --drive: case {r.name!r} is not MODEL/CONDITION; nothing names what to drive")
        if condition == "clear":
            continue  # clear against clear: the vacuous case, nothing to disturb
        check_condition(condition)
        student = args.student or model
        try:
            check_student(config, student)
        except DriveError as exc:
            raise ValueError(f"whatif --drive: case {r.name}: {exc} (pass --student)") from None
        profile = args.drive_profile.strip()
        if profile.lower() == "witness":
            profile = f"{src}:{r.name}:{args.profile_class}"
        plan.append((r.name, student, condition, profile))
    log = _log(args)
    out, memo = {}, {}
    for case, student, condition, profile in plan:
        out[case] = {}
        for col in res.columns:
            try:
                params, loop = world_setup(config.spec, col.inputs, col.vehicle)
            except DriveError as exc:
                out[case][col.label] = {"not_driven": str(exc)}
                continue
            key = (student, condition, profile, params, loop)
            if key not in memo:
                if log:
                    log(f"driving {student} in {condition} ({col.label}: {params.vehicle.name}, "
                        f"{params.speed:.4g} m/s)")
                memo[key] = redrive_kept(built, student, condition, params, loop, profile,
                                         folder=cache_root() / "whatif", trust_edited=args.trust_edited, log=log)
            out[case][col.label] = memo[key]
    files = (built.manifest or {}).get("files", {})
    study = {"name": config.name, "digest": (built.manifest or {}).get("digest"),
             "students": {s: files.get(f"{s}.pt") for s in sorted({p[1] for p in plan})},
             "captures": {"sha256": files.get("captures.npz")}}
    return out, study


def _format_drives(res, drives: dict) -> str:
    from ..closedloop.drive import _word
    from ..core.names import safe_text
    from ..sensitivity.whatif import _wrap

    keys = res.keys()
    lines = _wrap("driven: each case's student round its world study's laps on each column's vehicle and at its "
                  "speed; the drive's verdict and worst |CTE| / lane budget, m:")
    if not drives:
        return "\n".join(lines + ["  (no case to drive: only vacuous clear cases)"])
    w = max([len(safe_text(c)) for c in drives] + [len("tol (steering units)")]) + 2
    cells = {c: [] for c in drives}
    for c, per in drives.items():
        for col in res.columns:
            d = per[col.label]
            cells[c].append("not driven" if "not_driven" in d else
                            f"{_word(d['verdict'])} {d['worst_cte_m']:.3f} / {d['budget_m']:.3f}")
    cw = max([len(v) for vs in cells.values() for v in vs] + [len(k) for k in keys]) + 2
    tols = [f"{res.baseline.tol:.6g}"] + [f"{c.tol:.6g} ({c.tol - res.baseline.tol:+.2g})" for c in res.alternatives]
    cw = max([cw] + [len(t) + 2 for t in tols])
    lines.append(("  " + "case".ljust(w) + "".join(k.ljust(cw) for k in keys)).rstrip())
    lines.append(("  " + "tol (steering units)".ljust(w) + "".join(t.ljust(cw) for t in tols)).rstrip())
    for c, vs in cells.items():
        lines.append(("  " + safe_text(c).ljust(w) + "".join(v.ljust(cw) for v in vs)).rstrip())
    first = next(iter(drives.values()))
    profile = next((d["profile"] for d in first.values() if "profile" in d), "")
    lines += _wrap(f"profile: {profile}. pass: every lap kept |CTE| within the budget (lane - vehicle width) / 2 "
                   "of the column's vehicle; FAIL: a lap left the lane. A driven lap is one profile observed in "
                   "the simulator, not a proof; T_cl changes nothing that is driven.")
    for k, col in zip(keys, res.columns):
        why = sorted({per[col.label]["not_driven"] for per in drives.values() if "not_driven" in per[col.label]})
        for r in why:
            lines += _wrap(f"{k} not driven: {r}")
    return "\n".join(lines)
