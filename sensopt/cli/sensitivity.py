"""Commands that move the verdicts of a certificate with the tolerance inputs, without
certifying again: ``window`` (T_cl), ``sweep`` (a grid) and ``whatif`` (new inputs)."""
from __future__ import annotations

import argparse

import numpy as np

from .common import _guard, _write_record
from .results import _source_file


def _source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", help="a sensopt result JSON, a CSV 'case,lo,hi[,truth]' of certified "
                                  "bounds (steering units), or a study name (certified first, as demo does)")
    p.add_argument("--profile-class", dest="profile_class", default="triangle",
                   help="the profile class whose bounds are read from a result (default triangle)")
    p.add_argument("--vehicle", default=None,
                   help="a vehicle preset (tesla_model_3, compact_car, suv, delivery_van); its geometry "
                        "and dynamics replace the defaults")
    p.add_argument("--out", help="write the JSON record (with provenance) here")
    p.add_argument("--trust-edited", action="store_true",
                   help="read a result JSON even when it does not match its integrity digest "
                        "(edited by hand, or written by an older sensopt)")
    p.add_argument("--quiet", action="store_true")


def _override_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("inputs (each defaults to the result's own, or the vehicle preset's)")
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
    f = sub.add_parser("whatif", help="the verdict table under new inputs beside the nominal one")
    _source_args(f)
    _override_args(f)
    f.add_argument("--tolerance-model", dest="model", default="linear",
                   help=f"tolerance model: {models} (default linear)")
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
    cases, recorded = read_source(src, args.profile_class, trust_edited=args.trust_edited)
    nominal = recorded or ToleranceInputs()
    if args.vehicle:
        from ..vehicle import get_vehicle

        v = get_vehicle(args.vehicle)
        nominal = v.inputs(nominal.lane_width, nominal.speed, nominal.t_cl)
    return cases, nominal, {"cases": {"path": str(src), "sha256": file_sha256(src),
                                      "profile_class": args.profile_class}}


def _overridden(nominal, args):
    from dataclasses import replace

    changes = {k: getattr(args, k) for k in ("wheelbase", "vehicle_width", "lane_width", "speed",
                                              "t_cl", "delta_max_deg") if getattr(args, k) is not None}
    return replace(nominal, **changes), changes


def cmd_window(args) -> int:
    from ..sensitivity import tcl_window

    models = [m.strip() for m in args.models.split(",") if m.strip()]
    for m in models or [""]:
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


def cmd_whatif(args) -> int:
    from ..sensitivity import whatif

    _check_model(args.model)
    cases, nominal, inputs = _sensitivity_inputs(args)
    new, changes = _overridden(nominal, args)
    if args.vehicle:  # the preset replaced the geometry: say so against the result's own inputs
        nominal_source = "the result's inputs with the vehicle preset"
    else:
        nominal_source = "the result's inputs"
    res = whatif(cases, nominal, new, model=args.model, vehicle=args.vehicle)
    print(f"nominal: {nominal_source}")
    print(res.format())
    _write_record(args, "sensopt what-if: verdicts under new inputs beside the nominal ones",
                  {"whatif": res.as_dict()}, inputs,
                  {"nominal_inputs": nominal.as_dict(), "new_inputs": new.as_dict(),
                   "vehicle": args.vehicle, "model": args.model, "profile_class": args.profile_class})
    return 0

