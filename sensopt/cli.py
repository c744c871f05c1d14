"""The ``sensopt`` command line: certify, bounds, demo."""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__


def _tolerance_args(p: argparse.ArgumentParser) -> None:
    from . import defaults as d

    g = p.add_argument_group("tolerance inputs (defaults: the seed paper's Tesla Model 3 at 20 mph)")
    g.add_argument("--wheelbase", type=float, help=f"m (default {d.WHEELBASE_M})")
    g.add_argument("--vehicle-width", type=float, help=f"m, mirrors included (default {d.VEHICLE_WIDTH_M})")
    g.add_argument("--lane-width", type=float, help=f"m (default {d.LANE_WIDTH_M})")
    g.add_argument("--speed", type=float, help=f"m/s (default {d.SPEED_MS} = 20 mph)")
    g.add_argument("--t-cl", type=float, help=f"closed-loop reaction horizon, s (default {d.T_CL_S})")
    g.add_argument("--delta-max-deg", type=float, help=f"steering limit, deg (default {d.DELTA_MAX_DEG:g})")


def _defaults():
    from .options import DEFAULTS

    return DEFAULTS


def _bound_args(p: argparse.ArgumentParser) -> None:
    D = _defaults()
    p.add_argument("--pieces", type=int, help=f"equal pieces of s in [0,1] per pose (default {D.pieces})")
    p.add_argument("--method", choices=["crown", "forward", "alpha", "fast"],
                   help="crown: backward bounds (tight); forward: cheaper forward-only bounds; "
                        "fast: forward's hidden-layer bounds with crown's output pass (for wide "
                        "networks; never looser than forward); "
                        f"alpha: crown with the output's lower ReLU slopes optimised (never looser) "
                        f"(default {D.method})")
    p.add_argument("--device", help=f"cpu, cuda, cuda:N or auto (default {D.device})")
    p.add_argument("--batch", type=int,
                   help="(pose, piece) pairs bounded together (default: sized to the network)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or log lines")


def _criterion_args(p: argparse.ArgumentParser) -> None:
    from .criterion.profile import SOLVERS

    D = _defaults()
    g = p.add_argument_group("criterion: profile classes and branch and bound")
    g.add_argument("--profiles",
                   help="comma-separated profile classes: circle, square, triangle, rate:R, "
                        f"segments:K, monotone, onset, clearing, CLASS@windowW (default {','.join(D.profiles)})")
    g.add_argument("--gap", type=float,
                   help="stop refining a class when certified minus exhibited is below this "
                        f"fraction of tol (default {D.gap:g})")
    g.add_argument("--window",
                   help="localised criterion: worst mean over W consecutive poses; 'auto' (poses "
                        "covering speed x T_cl, from the captures' stations), a number, or 'off' "
                        f"(default {D.window})")
    g.add_argument("--max-pieces", type=int, help="pieces per case, all poses (default 64 per pose)")
    g.add_argument("--time-limit", type=float,
                   help=f"seconds of branch and bound per case (default {D.time_limit:g})")
    g.add_argument("--solver", choices=SOLVERS,
                   help="criterion back end: dp (exact programme), highs (MILP, dual bound), "
                        f"clarabel (LP relaxation via cvxpy) (default {D.solver})")
    g.add_argument("--check-solvers",
                   help="comma-separated back ends also run on the final pieces as a cross-check")
    g.add_argument("--exact", action="store_true", default=None,
                   help="also compute the exact line restriction (every linear region of D_p) and "
                        "replay each class's exact optimum as a witness; slow on real networks")
    g.add_argument("--no-refine", action="store_true", default=None,
                   help="no branch and bound: certify on the uniform pieces only (the seed paper's method)")


#: command-line flag (argparse dest) -> CertifyOptions field
_OPTION_FLAGS = ("pieces", "stride", "method", "device", "batch", "workers", "profiles", "gap",
                 "window", "max_pieces", "time_limit", "solver", "check_solvers", "exact")
_TOLERANCE_FLAGS = ("wheelbase", "vehicle_width", "lane_width", "speed", "t_cl", "delta_max_deg")


def _options(args, base=None):
    """The run's CertifyOptions: ``base`` (the defaults, or a study's [certify] table), then
    ``--config``, then every flag given on the command line; a bad value names its flag."""
    from .options import CertifyOptions
    from .params import ParameterError

    o = base if base is not None else CertifyOptions()
    if getattr(args, "config", None):
        o = CertifyOptions.from_toml(args.config, o)
    changes = {name: getattr(args, name) for name in _OPTION_FLAGS if getattr(args, name, None) is not None}
    if getattr(args, "no_refine", None):
        changes["refine"] = False
    for name, v in changes.items():
        try:
            o = o.replace(**{name: v})
        except ParameterError as exc:
            raise ParameterError(f"--{name.replace('_', '-')}: {exc}") from None
    tol = {k: getattr(args, k) for k in _TOLERANCE_FLAGS if getattr(args, k, None) is not None}
    if tol:
        try:
            o = o.replace(tolerance=tol)
        except ParameterError as exc:
            raise ParameterError(f"tolerance flags: {exc}") from None
    return o


def _input_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="a state dict (.pth/.pt), read with weights_only=True")
    p.add_argument("--arch", required=True,
                   help="architecture: a preset (s_clear_84x28, s_mixed_84x28, ...), "
                        "'student:c=8,16,16;fc=32[;k=5,5,3;s=2,2,2;in=3x28x84]' or a .toml file")
    p.add_argument("--captures", required=True, help="an .npz or a folder of PNGs (see README)")
    p.add_argument("--preprocess", help="a preprocess .toml for PNG folders (crop_rows, crop_cols, size)")
    p.add_argument("--conditions", help="comma-separated condition names (default: all, plus the vacuous clear row)")
    p.add_argument("--stride", type=int, help="use every stride-th pose (default 1)")


def _source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", help="a sensopt result JSON, a CSV 'case,lo,hi[,truth]' of certified "
                                  "bounds (steering units), or a study name (certified first, as demo does)")
    p.add_argument("--class", dest="profile_class", default="triangle",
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


def _sensitivity_parsers(sub) -> None:
    from .defaults import TOLERANCE_MODELS as MODELS

    models = ",".join(MODELS)
    w = sub.add_parser("window", help="T_cl robustness window: where every verdict equals the truth")
    _source_args(w)
    _override_args(w)
    w.add_argument("--models", default=models, help=f"tolerance models (default {models})")
    s = sub.add_parser("sweep", help="tol and every verdict on a grid of inputs (CSV, figure)")
    _source_args(s)
    _override_args(s)
    s.add_argument("--grid", action="append", required=True, metavar="PARAM=START:STOP:N",
                   help="a parameter grid, e.g. t_cl=0.5:3:26 or speed=5,10,20 (repeat for more)")
    s.add_argument("--model", default="linear", help=f"tolerance model: {models} (default linear)")
    s.add_argument("--csv", help="write one row per grid point here")
    s.add_argument("--plot", help="write a contour figure of tol and each verdict here (needs matplotlib)")
    f = sub.add_parser("whatif", help="the verdict table under new inputs beside the nominal one")
    _source_args(f)
    _override_args(f)
    f.add_argument("--model", default="linear", help=f"tolerance model: {models} (default linear)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sensopt",
        description="Prove, or refute with a witness, that a steering network keeps its lane "
                    "under a clear-to-condition disturbance family.")
    parser.add_argument("--version", action="version", version=f"sensopt {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log lines (-vv: debugging detail); before the command")
    parser.add_argument("-q", dest="log_quiet", action="store_true",
                        help="warnings and errors only (as every command's --quiet); before the command")
    sub = parser.add_subparsers(dest="command", required=True)

    c = sub.add_parser("certify", help="certified and exhibited road-averaged bias per condition")
    _input_args(c)
    _bound_args(c)
    c.add_argument("--workers", type=int, default=None,
                   help="processes certifying conditions side by side, one thread each (default 1)")
    _criterion_args(c)
    _tolerance_args(c)
    c.add_argument("--config", metavar="RUN.toml",
                   help="a run file with a [certify] table (any option; [certify.tolerance] for the "
                        "tolerance inputs); flags given on the command line override it")
    c.add_argument("--out", help="write the result JSON here (finished cases are kept in OUT.parts/ "
                                 "so an interrupted run resumes); - writes it to standard output")
    _result_args(c)
    c.add_argument("--closed-loop", help="a world study's closedloop.json: joined to the table by "
                                         "model (checkpoint file name) and condition")
    c.add_argument("--drive", metavar="STUDY",
                   help="a world study whose student --model is and whose captures --captures are: "
                        "drive the witnesses of every case that is not certified round its laps")
    c.add_argument("--cte", metavar="STUDY",
                   help="a world study whose student --model is and whose captures --captures are: "
                        "also certify the cross-track error of every case through the study's closed "
                        "loop (no T_cl; minutes a case)")
    c.add_argument("--cte-model-error", choices=("validated", "envelope", "none"), default="validated",
                   help="the CTE criterion's model-error allowance (default validated: the model's "
                        "measured error on a lap's worst |CTE| against driven bias laps; docs/cte.md)")

    b = sub.add_parser("bounds", help="write per-pose, per-piece bounds to an .npz")
    _input_args(b)
    _bound_args(b)
    b.add_argument("--out", required=True, help="the .npz to write")

    d = sub.add_parser("demo", help="build (or reuse) the default study and print its table")
    d.add_argument("--study", default="highway", help="a study name from studies/ or a .toml path "
                   "(default highway, which ships pre-built; synthetic is the analytic stand-in)")
    d.add_argument("--drive", action="store_true",
                   help="drive the witnesses of every case that is not certified (world studies; "
                        "about a minute per witness on the highway)")
    d.add_argument("--cte", action="store_true",
                   help="also certify the cross-track error of every case through the closed loop "
                        "(world studies; no T_cl; 1-3 minutes a case, the models cached)")
    d.add_argument("--cte-model-error", choices=("validated", "envelope", "none"), default="validated",
                   help="the CTE criterion's model-error allowance (default validated; docs/cte.md)")
    _sensitivity_parsers(sub)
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
    wc.add_argument("--precision", type=float, default=1e-4, help="bisection width on the bias (default 1e-4)")
    wc.add_argument("--out", help="write the JSON record (with provenance) here")
    wc.add_argument("--quiet", action="store_true")
    wd = wsub.add_parser("drive", help="drive a student round the study's laps through a disturbance "
                                       "strength profile (a constant, a certify witness or a CSV)")
    wd.add_argument("name", help="a world study name (highway, arterial) or a .toml path")
    wd.add_argument("--model", required=True, help="the student that drives (a student name of the study)")
    wd.add_argument("--condition", required=True, help="the condition blended in (fog, night, low_sun)")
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
    ws.add_argument("--out", help="write the JSON record (with provenance) here")
    ws.add_argument("--quiet", action="store_true")
    d.add_argument("--out", help="result JSON (default: demo-STUDY.json in the results folder, "
                                 "$SENSOPT_RESULTS or ~/.local/share/sensopt/results)")
    d.add_argument("--device", help="cpu, cuda, cuda:N or auto (default: the study's, else cpu)")
    d.add_argument("--workers", type=int, default=None,
                   help="processes certifying conditions side by side, one thread each "
                        "(default: the CPU cores, at most one per condition)")
    d.add_argument("--quiet", action="store_true")
    d.add_argument("--config", metavar="RUN.toml",
                   help="a run file with a [certify] table, over the study's own [certify] table")
    _result_args(d)
    r = sub.add_parser("report", help="a report folder: Markdown, a self-contained HTML page and the "
                                      "seed paper's figures, drawn from a result's own data")
    r.add_argument("source", help="a result JSON, or a study name (its certificate, certified first if needed)")
    r.add_argument("--to", help="the folder to write (default: RESULT-report next to the result)")
    r.add_argument("--trust-edited", action="store_true",
                   help="read a result that does not match its integrity digest")
    r.add_argument("--quiet", action="store_true")
    s = sub.add_parser("show", help="reprint a saved result: Table 1, the class table, the CTE table")
    s.add_argument("result", help="a result JSON (certify --out, demo)")
    s.add_argument("--csv", help="also write the flat table (one row per case and class) here")
    s.add_argument("--json", action="store_true", help="print the result's JSON (verified) instead of tables")
    s.add_argument("--trust-edited", action="store_true",
                   help="read a result that does not match its integrity digest")
    s.add_argument("--fail-on", choices=FAIL_ON, default="inconclusive",
                   help="exit code from the saved verdicts, as certify's (default inconclusive)")
    return parser


FAIL_ON = ("inconclusive", "violated", "never")


def _result_args(p) -> None:
    p.add_argument("--csv", help="also write the flat table (one row per case and class; pandas reads it as is)")
    p.add_argument("--fail-on", choices=FAIL_ON, default="inconclusive",
                   help="exit 1 on a violated case and 3 on an inconclusive or timed-out one (inconclusive, "
                        "the default), only 1 (violated), or always 0 (never); bad input exits 2")


def _device(name: str) -> str:
    from .params import device

    return device(name)


def _load_inputs(args):
    from .architecture import parse_arch
    from .captures import Preprocess, read_captures
    from .family import require_frames_match
    from .network import load_network
    from .provenance import file_sha256

    arch = parse_arch(args.arch)
    network = load_network(args.model, arch)
    pre = Preprocess.from_toml(args.preprocess) if args.preprocess else None
    captures = read_captures(args.captures, preprocess=pre)
    require_frames_match(captures.frame_shape, network)
    inputs = {
        "model": {"path": str(args.model), "sha256": file_sha256(args.model),
                  "fingerprint": network.fingerprint(), "arch": arch.spec()},
        "captures": {"path": str(args.captures), "sha256": captures.sha256,
                     "preprocess": None if pre is None else repr(pre)},
    }
    if args.preprocess:
        inputs["preprocess"] = {"path": str(args.preprocess), "sha256": file_sha256(args.preprocess)}
    conditions = None
    if args.conditions is not None:
        conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
        if not conditions:
            raise ValueError(f"--conditions {args.conditions!r} names no condition "
                             f"(leave it out for all of them)")
    return network, captures, inputs, conditions


def _log(args):
    """The stage log of a command: lines on stderr through the ``sensopt`` logger (INFO),
    None when quiet."""
    if args.quiet:
        return None
    return logging.getLogger("sensopt").info


def _configure_logging(args) -> None:
    """``sensopt`` logger to stderr, message only: INFO by default, DEBUG with -vv,
    WARNING with -q or a command's --quiet (warnings are never silenced)."""
    if getattr(args, "log_quiet", False):
        args.quiet = True
    level = logging.WARNING if getattr(args, "quiet", False) else logging.DEBUG if args.verbose > 1 else logging.INFO
    log = logging.getLogger("sensopt")
    log.setLevel(level)
    if not any(isinstance(h, _Stderr) for h in log.handlers):
        h = _Stderr()
        h.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(h)
        log.propagate = False


class _Stderr(logging.StreamHandler):
    """A log handler that writes to whatever sys.stderr is when a line is written."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def _certify(network, captures, inputs, conditions, options, args, parts: Path | None):
    from .certification import certify_study

    return certify_study(network, captures, options, conditions=conditions, inputs=inputs,
                         checkpoint=parts, log=_log(args),
                         progress=not args.quiet and sys.stderr.isatty())


def _parts(out: Path | None, tag: str = "") -> Path | None:
    return out.with_name(out.name + tag + ".parts") if out else None


def _join_closed_loop(loop: dict | None, cases: list) -> None:
    """Add each case's closed-loop record (keyed model/condition), without its traces."""
    if not loop:
        return
    for c in cases:
        k = loop["cases"].get(f"{c['model']}/{c['condition']}")
        c["closed_loop"] = k and {f: v for f, v in k.items() if f != "traces"}


def _drive_study(name, network, captures, stride, flag="--drive"):
    """The built world study ``name`` whose student ``network`` is and whose captures are
    ``captures`` (for ``certify --drive`` and ``--cte``); a one-line error otherwise."""
    from .study import build_study, load_study

    if stride != 1:
        raise ValueError(f"{flag} needs every captured pose (--stride 1): a witness is placed "
                         "at the study's captured poses")
    config = load_study(name)
    if config.kind != "world":
        raise ValueError(f"{flag} {name}: not a world study ({config.kind}); no closed loop")
    built = build_study(config)
    if captures.sha256 != built.captures().sha256:
        raise ValueError(f"{flag} {name}: --captures are not the study's captures "
                         f"({built.captures_path})")
    mine = network.fingerprint()
    for student, _, _ in built.students:
        if built.network(student).fingerprint() == mine:
            return built, student
    raise ValueError(f"{flag} {name}: --model is none of the study's students "
                     f"({', '.join(s for s, _, _ in built.students)})")


def _confirm(built, cases, out, args, student=None) -> None:
    """Drive the witnesses of the cases that are not certified (``case['driven']``)."""
    import tempfile

    from .world.confirm import confirm_cases

    parts = _parts(out, ".drive") or Path(tempfile.gettempdir()) / f"sensopt-drive-{built.config.name}"
    confirm_cases(built, cases, parts, _log(args), student)


def _cte(built, cases, out, args, student=None) -> None:
    """Certify the CTE of every non-vacuous case (``case['cte']``)."""
    from .study import cache_root
    from .world.cte import CteOptions, cte_cases

    parts = cache_root() / "cte"  # the identified models are a cache, kept between runs
    cte_cases(built, cases, CteOptions(model_error=args.cte_model_error), parts, _log(args), student)


def cmd_certify(args) -> int:
    import json

    options = _options(args)
    network, captures, inputs, conditions = _load_inputs(args)
    out = _out_path(args)
    loop = None
    if args.closed_loop:
        try:
            loop = json.loads(Path(args.closed_loop).read_text())
            loop["cases"]
        except (OSError, ValueError, KeyError, TypeError):
            raise ValueError(f"--closed-loop {args.closed_loop}: not a closed-loop record "
                             f"(closedloop.json of a world study)") from None
    built, student = _drive_study(args.drive, network, captures, options.stride) if args.drive else (None, None)
    cte_built, cte_student = (_drive_study(args.cte, network, captures, options.stride, "--cte") if args.cte
                              else (None, None))
    if built is not None and loop is None:
        loop = built.closed_loop
    if cte_built is not None and loop is None:
        loop = cte_built.closed_loop
    payload = _certify(network, captures, inputs, conditions, options, args, _parts(out))
    _join_closed_loop(loop, payload["cases"])
    if built is not None:
        _confirm(built, payload["cases"], out, args, student)
    if cte_built is not None:
        _cte(cte_built, payload["cases"], out, args, cte_student)
    with _tables_to(args):
        _print_tables(payload["cases"], classes=True)
    return _finish(args, out, payload, [_parts(out), _parts(out, ".drive")])


def _print_tables(cases: list, classes: bool) -> None:
    """Table 1 with the columns the cases support, then the summary or the class table."""
    from .report import BETWEEN_NOTE, columns, format_classes, format_cte, format_table, summary

    print(format_table(cases, columns(cases)))
    if any((c.get("driven") or {}).get("between_test_cases") for c in cases):
        print(BETWEEN_NOTE)
    print()
    if classes:
        print(format_classes(cases))
    else:
        print(summary(cases))
    if any(c.get("cte") for c in cases):
        print()
        print(format_cte(cases))


def _out_path(args) -> Path | None:
    """``--out`` as a path; None for none or ``-`` (standard output, no resume parts)."""
    return Path(args.out) if args.out and args.out != "-" else None


def _tables_to(args):
    """Tables go to stdout, or to stderr when the JSON does (``--out -``)."""
    return _stdout_to_stderr() if getattr(args, "out", None) == "-" else _nothing()


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _finish(args, out: Path | None, payload: dict, parts: list) -> int:
    """Write the result (a file, or stdout for ``--out -``) and ``--csv``; the exit code."""
    from .storage import json_text, write_json

    if args.out == "-":
        sys.stdout.write(json_text(payload))
    elif out:
        write_json(out, payload)
        for p in parts:
            if p and p.exists():
                shutil.rmtree(p)
        print(f"wrote {out}")
    if getattr(args, "csv", None):
        _write_csv(args.csv, payload)
    return exit_code(payload["cases"], getattr(args, "fail_on", "inconclusive"))


def _write_csv(path, payload: dict) -> None:
    from .results import StudyResult
    from .storage import write_text

    write_text(path, StudyResult.from_dict(payload, "result").to_csv())
    print(f"wrote {path}", file=sys.stderr)


def exit_code(cases: list, fail_on: str = "inconclusive") -> int:
    """0 certified, 1 a case violated, 3 a case inconclusive or timed out (see EXIT_CODES);
    a case's CTE verdict counts as well as its lap-mean one. ``fail_on``: ``inconclusive``
    (1 and 3), ``violated`` (only 1), ``never`` (always 0)."""
    if fail_on == "never":
        return 0
    verdicts = set()
    for c in cases:
        if c.get("vacuous"):
            continue
        verdicts.add(c["verdict"])
        if c.get("cte"):
            verdicts.add(c["cte"]["verdict"])
    if "violated" in verdicts:
        return 1
    if fail_on == "inconclusive" and verdicts & {"inconclusive", "timeout"}:
        return 3
    return 0


def cmd_bounds(args) -> int:
    import json

    from .bounds import bound_family
    from .bounds.margin import MARGIN_RULE
    from .bounds.piecewise import PreparedNetwork
    from .family import make_family
    from .names import safe_text
    from .provenance import provenance

    from . import params
    from .storage import OutputError, write_npz

    out = Path(args.out)
    o = _options(args)
    network, captures, inputs, conditions = _load_inputs(args)
    caps = captures.select(stride=o.stride, conditions=conditions)
    dev = _device(o.device)
    net = network.to(device=dev)
    prep = PreparedNetwork.of(net)
    params.pieces(o.pieces, caps.P)
    params.batch(o.batch, max(b.size for b in prep.compiled.blocks))
    arrays = {}
    for name in caps.condition_names:
        family = make_family(*caps.segment(name), name, device=dev)
        t0 = time.perf_counter()
        pb = bound_family(net, family, o.pieces, o.method, batch=o.batch,
                          progress=not args.quiet and sys.stderr.isatty(), prepared=prep)
        for k, v in pb.to_arrays().items():
            arrays[f"{name}/{k}"] = v
        if not args.quiet:
            print(f"{safe_text(name)}: {caps.P} poses x {o.pieces} pieces in "
                  f"{time.perf_counter() - t0:.2f} s", file=sys.stderr)
    parameters = {"pieces": o.pieces, "stride": o.stride, "method": o.method,
                  "margin": MARGIN_RULE, "margin_a_priori": prep.margin, "dtype": "float64", "conditions": list(caps.condition_names),
                  "layout": "per condition: a, b (piece ends), lo, hi (bounds on f), lin_lo, lin_hi "
                            "(slope, intercept in s), f0, f1, dev_lo, dev_hi (bounds on D = f - f0)"}
    record = json.dumps(provenance(inputs, parameters))
    arrays["provenance_json"] = np.array(record)
    try:
        write_npz(out, **arrays)
    except OutputError as exc:  # the bounds are computed: keep them
        import hashlib
        import tempfile

        tag = hashlib.sha256(record.encode()).hexdigest()[:12]
        fallback = Path(tempfile.gettempdir()) / f"sensopt-bounds-{tag}.npz"
        try:
            write_npz(fallback, **arrays)
        except OutputError as again:
            raise OutputError(f"{exc}; keeping the bounds failed too ({again})") from None
        raise OutputError(f"{exc}; the computed bounds were saved to {fallback} instead") from None
    print(f"wrote {out}")
    return 0


def cmd_demo(args) -> int:
    """Build or reuse a study, certify every student on its captures, print Table 1."""
    from .provenance import file_sha256
    from .study import build_study, load_study

    from .study import results_root

    config = load_study(args.study)
    options = _options(args, config.certify)  # the study's [certify] table, then the flags
    built = build_study(config, log=_log(args) or (lambda m: None))
    captures = built.captures()
    out = _out_path(args) if args.out else results_root() / f"demo-{config.name}.json"
    if args.workers is None and options.workers == _defaults().workers:  # the cores, one a condition
        options = options.replace(workers=max(1, min(os.cpu_count() or 1, len(captures.condition_names) + 1)))
    kind = ("synthetic stand-in for the built-in world; see README" if config.kind == "synthetic"
            else f"built-in world, route {config.spec.route}")
    print(f"study {config.name}: {captures.P} poses ({kind})")
    cases, parts, runs = [], [], []
    for name, path, arch in built.students or (("", built.model_path, built.arch),):
        network = built.network(name or None)
        inputs = {
            "study": {"name": config.name, "config": str(config.path),
                      "config_sha256": file_sha256(config.path)},
            "model": {"path": str(path), "sha256": file_sha256(path),
                      "fingerprint": network.fingerprint(), "arch": arch},
            "captures": {"path": str(built.captures_path), "sha256": captures.sha256},
        }
        part = _parts(out, f".{name}" if name else "")
        payload = _certify(network, captures, inputs, None, options, args, part)
        cases += payload["cases"]
        runs.append(payload)
        parts.append(part)
    _join_closed_loop(built.closed_loop, cases)
    if args.drive:
        if config.kind != "world":
            raise ValueError(f"--drive needs a world study; {config.name} is {config.kind}")
        _confirm(built, cases, out, args)
    if args.cte:
        if config.kind != "world":
            raise ValueError(f"--cte needs a world study; {config.name} is {config.kind}")
        _cte(built, cases, out, args)
    with _tables_to(args):
        _print_tables(cases, classes=False)
    prov = runs[0]["provenance"]  # the parameters are the same for every student
    if len(runs) > 1:
        prov["inputs"]["models"] = [r["provenance"]["inputs"]["model"] for r in runs]
        prov["inputs"].pop("model")
        prov["inputs"].pop("network", None)
    from .results import stamp

    payload = stamp({"what": runs[0]["what"], "notes": runs[0]["notes"], "tol": runs[0]["tol"],
                     "study": config.name, "cases": cases, "provenance": prov})
    return _finish(args, out, payload, parts + [_parts(out, ".drive")])


def cmd_show(args) -> int:
    """Reprint a saved certificate; nothing is evaluated (no torch)."""
    from .results import read_result

    result = read_result(args.result, trust_edited=args.trust_edited)
    payload = result.to_dict()
    if args.json:
        import json

        print(json.dumps(payload, indent=1))
    else:
        p = result.parameters
        print(f"{args.result}: {len(result.cases)} cases, tol {result.tol:.6g}"
              + (f", study {result.study}" if result.study else "")
              + (f", {p.get('pieces')} pieces, method {p.get('method')}" if p else ""))
        _print_tables(payload["cases"], classes=True)
    if args.csv:
        _write_csv(args.csv, payload)
    return exit_code(payload["cases"], args.fail_on)


def _sensitivity_inputs(args):
    """(cases, nominal inputs, provenance inputs) from a result file, a CSV or a study."""
    from .provenance import file_sha256
    from .sensitivity import read_source
    from .tolerance import ToleranceInputs

    src = _source_file(args.source, args.quiet)
    cases, recorded = read_source(src, args.profile_class, trust_edited=args.trust_edited)
    nominal = recorded or ToleranceInputs()
    if args.vehicle:
        from .vehicle import get_vehicle

        v = get_vehicle(args.vehicle)
        nominal = v.inputs(nominal.lane_width, nominal.speed, nominal.t_cl)
    return cases, nominal, {"cases": {"path": str(src), "sha256": file_sha256(src),
                                      "profile_class": args.profile_class}}


def _source_file(source: str, quiet: bool) -> Path:
    """A result file, or for a study name its certificate (reused while the study's files
    and this sensopt's commit are unchanged, certified first otherwise, as demo does)."""
    src = Path(source)
    if src.exists():
        return src
    from .study import available_studies, results_root

    if source not in available_studies() and not source.endswith(".toml"):
        raise ValueError(f"{source}: neither a file nor a study name "
                         f"(studies: {', '.join(available_studies())})")
    src = results_root() / f"{Path(source).stem}-certificate.json"
    if _certificate_current(src, source):
        if not quiet:
            print(f"using {src}: its inputs' hashes match the study (delete it to certify again)",
                  file=sys.stderr)
    else:
        if not quiet:
            print(f"certifying study {source} first (as `sensopt demo` does) -> {src}", file=sys.stderr)
        demo = build_parser().parse_args(["demo", "--study", source, "--out", str(src), "--fail-on", "never"]
                                         + (["--quiet"] if quiet else []))
        with _stdout_to_stderr(discard=quiet):
            cmd_demo(demo)
    return src


def cmd_report(args) -> int:
    """The report folder of a result (or of a study's certificate)."""
    from .pages import write_report
    from .results import read_result

    src = _source_file(args.source, args.quiet)
    result = read_result(src, trust_edited=args.trust_edited)
    built = _built_of(result)
    folder = Path(args.to) if args.to else src.with_name(src.stem + "-report")
    write_report(result.to_dict(), folder, built=built)
    print(f"wrote {folder / 'report.md'} and {folder / 'report.html'}"
          + ("" if built else " (no study to read frames and networks from: figures that need them are skipped)"))
    return 0


def _built_of(result):
    """The built study a result certified (its captures' digest must match), or None."""
    from .study import StudyError, available_studies, build_study, load_study

    if not result.study or result.study not in available_studies():
        return None
    try:
        built = build_study(load_study(result.study), log=lambda m: None)
    except StudyError:
        return None
    recorded = (result.provenance.get("inputs") or {}).get("captures", {}).get("sha256")
    return built if recorded and built.captures().sha256 == recorded else None


def _certificate_current(path: Path, study: str) -> bool:
    """A saved study certificate is reused when the study's config, captures and every
    model file still hash to what its provenance recorded, with this sensopt's commit."""

    from .provenance import file_sha256, git_commit
    from .study import build_study, load_study

    if not path.exists():
        return False
    from .results import read_result

    try:
        prov = read_result(path).provenance
        config = load_study(study)
        built = build_study(config, log=lambda m: None)
        recorded = prov["inputs"]
        models = recorded.get("models") or [recorded["model"]]
        files = [(config.path, recorded["study"]["config_sha256"]),
                 (built.captures_path, recorded["captures"]["sha256"])]
        files += [(p, m["sha256"]) for (_, p, _), m in zip(built.students, models)]
        now = git_commit()
        same_code = prov.get("git") == now and now.get("commit") and not now.get("dirty")
        return same_code and len(models) == len(built.students or [1]) and all(
            file_sha256(p) == h for p, h in files)
    except (OSError, ValueError, KeyError, TypeError):
        return False


class _stdout_to_stderr:
    """Keep a nested command's printed tables off this command's stdout (or drop them)."""

    def __init__(self, discard: bool = False):
        self.discard = discard

    def __enter__(self):
        import io

        self.saved = sys.stdout
        sys.stdout = io.StringIO() if self.discard else sys.stderr

    def __exit__(self, *exc):
        sys.stdout = self.saved


def _overridden(nominal, args):
    from dataclasses import replace

    changes = {k: getattr(args, k) for k in ("wheelbase", "vehicle_width", "lane_width", "speed",
                                              "t_cl", "delta_max_deg") if getattr(args, k) is not None}
    return replace(nominal, **changes), changes


def _write_record(args, what: str, record: dict, inputs: dict, parameters: dict) -> None:
    from .provenance import provenance
    from .report import write_json

    if args.out:
        write_json(args.out, {"what": what, **record, "provenance": provenance(inputs, parameters)})
        print(f"wrote {args.out}")


def cmd_window(args) -> int:
    from .sensitivity import tcl_window

    models = [m.strip() for m in args.models.split(",") if m.strip()]
    for m in models or [""]:
        _check_model(m, "--models")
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
    from .names import safe_text
    from .results import ResultError, read_result

    try:
        result = read_result(path, trust_edited=args.trust_edited)
    except ResultError:  # a CSV of bounds, say: it has no CTE records
        return []
    rows = [{"model": c.model, "condition": c.condition, "cte": c.other["cte"]}
            for c in result.cases if c.other.get("cte")]
    if not rows:
        return []
    print("CTE criterion (no T_cl): margin = budget - certified worst |CTE|, per case")
    out = []
    for c in rows:
        k = c["cte"]
        print(f"  {safe_text(c['model'])}/{safe_text(c['condition'])}: {k['verdict']}, margin "
              f"{k['margin_m']:+.3f} m (certified worst {k['certified_worst_cte_m']:.3f} m, "
              f"budget {k['budget_m']:.3f} m)")
        out.append({"case": f"{c['model']}/{c['condition']}", "verdict": k["verdict"],
                    "margin_m": k["margin_m"], "certified_worst_cte_m": k["certified_worst_cte_m"],
                    "budget_m": k["budget_m"]})
    print()
    return out


def _check_model(name: str, flag: str = "--model") -> None:
    from .defaults import TOLERANCE_MODELS as MODELS

    if name not in MODELS:
        raise ValueError(f"{flag} {name!r}: not a tolerance model; choose one of {', '.join(MODELS)}")


def _grid(spec: str):
    name, sep, values = spec.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not values:
        raise ValueError(f"--grid {spec!r}: use PARAM=START:STOP:N or PARAM=v1,v2,...")
    try:
        if ":" in values:
            a, b, n = values.split(":")
            if int(n) < 2:
                raise ValueError
            return name, np.linspace(float(a), float(b), int(n))
        return name, np.array([float(v) for v in values.split(",")])
    except ValueError:
        raise ValueError(f"--grid {spec!r}: use PARAM=START:STOP:N (N >= 2) or PARAM=v1,v2,...") from None


def cmd_sweep(args) -> int:
    from .sensitivity import plot_sweep, sweep

    _check_model(args.model)
    grids = {}
    for name, values in map(_grid, args.grid):
        if name in grids:
            raise ValueError(f"--grid {name} is given twice; give each parameter one grid")
        grids[name] = values
    cases, nominal, inputs = _sensitivity_inputs(args)
    base, _ = _overridden(nominal, args)
    res = sweep(cases, base, grids, model=args.model, vehicle=args.vehicle)
    shape = "x".join(str(len(v)) for v in grids.values())
    tol = np.asarray(res.tol, dtype=float)
    print(f"sweep over {', '.join(grids)} ({shape} points, model {args.model}): "
          f"tol from {np.nanmin(tol):.6g} to {np.nanmax(tol):.6g}")
    for name, v in res.verdicts.items():
        vals, counts = np.unique(np.asarray(v), return_counts=True)
        print(f"  {name:32s} " + ", ".join(f"{a} {c}" for a, c in zip(vals, counts)))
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
    from .sensitivity import whatif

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


def cmd_world(args) -> int:
    from .study import build_study, load_study

    config = load_study(args.name)
    if config.kind != "world":
        raise ValueError(f"study {args.name!r} is not a world study")
    if args.world_command == "calibrate":
        return _calibrate(config, args)
    if args.world_command == "drive":
        return _drive(config, args)
    if args.world_command == "strengths":
        return _strengths(config, args)
    t0 = time.perf_counter()
    built = build_study(config, log=_log(args) or (lambda m: None),
                        into=Path(args.into) if args.into else None)
    print(f"study {config.name} built in {built.folder} ({time.perf_counter() - t0:.0f} s this run)")
    from .world.build import FEET

    for key, c in built.closed_loop["cases"].items():
        worst = f"{c['worst_cte_m'] / FEET:.2f} ft" if c["passed"] else "exceeds"
        print(f"  {key:32s} {'PASS' if c['passed'] else 'FAIL'}  worst |CTE| {worst}")
    return 0


def _calibrate(config, args) -> int:
    from .provenance import provenance
    from .report import write_json
    from .study import build_study
    from .world.calibrate import calibrate_study

    log = _log(args) or (lambda m: None)
    built = build_study(config, log=log)
    which = None if args.which == "all" else [w.strip() for w in args.which.split(",") if w.strip()]
    if not args.precision > 0:
        raise ValueError(f"--precision must be positive, got {args.precision}")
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
    from .provenance import provenance
    from .report import write_json
    from .study import build_study, cache_root
    from .world.strengths import SWEEP, run_sweep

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
    res = run_sweep(built, students, conditions, cache_root() / "cte", args.workers, log, **opts)
    sm = res["summary"]
    print(f"{config.name}: {sm['points']} points, {sm['driven_pass']} drive clean")
    print(f"  CTE verdict agrees with the driven laps at {sm['cte_agrees']} of {sm['points']}")
    print(f"  lap mean at its best single T_cl ({sm['lap_mean_best_t_cl_s'] or float('nan'):.2f} s) agrees at "
          f"{sm['lap_mean_best_agrees']}; at 1.85 s at {sm['lap_mean_1.85s_agrees']}")
    print(f"  certified worst CTE below the driven worst CTE at {sm['certified_below_driven']} points"
          + (f": {', '.join(sm['certified_below_driven_points'])}" if sm["certified_below_driven"] else ""))
    if args.out:
        inputs = {"study": {"name": config.name, "digest": built.manifest.get("digest")},
                  "students": {s: built.manifest.get("files", {}).get(f"{s}.pt") for s in students or names}}
        write_json(args.out, {"what": "sensopt strength sweep: lap-mean and CTE verdicts against driven laps",
                              **res, "provenance": provenance(inputs, {**opts, "sweep": {k: list(v[1]) for k, v in SWEEP.items()},
                                                                       "loop": config.spec.loop.as_dict()})})
        print(f"wrote {args.out}")
    return 0


def _drive(config, args) -> int:
    from .provenance import provenance
    from .storage import write_json
    from .study import build_study
    from .world.drive import check_condition, check_student, drive_profile, format_drive, parse_profile_spec

    check_student(config, args.model)  # before any build
    check_condition(args.condition)
    log = _log(args) or (lambda m: None)
    built = build_study(config, log=log)
    profile = parse_profile_spec(args.profile, built, trust_edited=args.trust_edited)
    result = drive_profile(built, args.model, args.condition, profile, physical=args.physical, log=log)
    print(format_drive(result))
    if args.out:
        files = built.manifest.get("files", {})
        inputs = {"study": {"name": config.name, "digest": built.manifest.get("digest")},
                  "student": {"name": args.model, "file": f"{args.model}.pt",
                              "sha256": files.get(f"{args.model}.pt")},
                  "captures": {"sha256": files.get("captures.npz")}}
        if profile.kind == "witness":
            inputs["result"] = {k: profile.source.get(k) for k in ("path", "sha256", "case", "class", "side")}
        elif profile.kind == "csv":
            inputs["profile_csv"] = {k: profile.source.get(k) for k in ("path", "sha256")}
        spec = config.spec
        params = {"profile": args.profile, "condition": args.condition, "physical": bool(args.physical),
                  "trust_edited": bool(args.trust_edited), "route": spec.route, "loop": spec.loop.as_dict(),
                  "laps": spec.laps, "budget_m": result.budget_m, "crop": {
                      "rows": list(spec.crop_rows), "size": list(spec.size), "supersample": spec.supersample}}
        write_json(args.out, {"what": "sensopt world drive: a student's laps through a disturbance profile",
                              "drive": result.as_dict(), "provenance": provenance(inputs, params)})
        print(f"wrote {args.out}")
    return 0


EXIT_CODES = {0: "every non-vacuous case certified (or --fail-on never)",
              1: "a case violated: a witness the network evaluates leaves tol (or the lane)",
              2: "bad input, an unwritable output or a back end that gave no answer (one line on stderr)",
              3: "a case inconclusive or timed out, none violated",
              130: "interrupted (finished cases are kept; a rerun resumes)"}


def main(argv=None) -> int:
    """The command line; returns the exit code (see :data:`EXIT_CODES`)."""
    from .errors import SensoptError
    from .names import safe_text
    from .storage import check_target

    args = build_parser().parse_args(argv)
    _configure_logging(args)
    handlers = {"certify": cmd_certify, "bounds": cmd_bounds, "demo": cmd_demo, "world": cmd_world,
                "window": cmd_window, "sweep": cmd_sweep, "whatif": cmd_whatif, "show": cmd_show,
                "report": cmd_report}
    try:
        for target in ("out", "csv", "plot"):  # refuse an unwritable output before any work
            if getattr(args, target, None) not in (None, "-"):
                check_target(getattr(args, target))
        return handlers[args.command](args)
    except (SensoptError, ValueError, FileNotFoundError) as exc:
        print(f"sensopt: error: {safe_text(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sensopt: interrupted; finished cases are kept and a rerun resumes from them",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
