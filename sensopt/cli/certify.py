"""Commands that certify: ``certify`` (a network on captures), ``bounds`` (per-piece bounds to
an .npz) and ``demo`` (every student of a study)."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from .common import _bound_args, _cpu_times, _criterion_args, _defaults, _device, _finish, _guard, _input_args, _load_inputs, _log, _options, _out_path, _parts, _print_tables, _result_args, _stage_total, _tables_to, _tolerance_args


def _cte_model_error_arg(p) -> None:
    p.add_argument("--cte-model-error", choices=("validated", "envelope", "none"), default=None,
                   help="with --cte: the CTE criterion's model-error allowance (default validated: the model's "
                        "measured error on a lap's worst |CTE| against driven bias laps; docs/cte.md)")


def _check_cte_model_error(args) -> None:
    """--cte-model-error is the CTE criterion's: without --cte it would change nothing."""
    if args.cte_model_error is not None and not args.cte:
        raise ValueError(f"--cte-model-error {args.cte_model_error} applies to the CTE criterion: "
                         "add --cte, or leave it out")


def add_parsers(sub) -> None:
    """certify, bounds, demo."""
    c = sub.add_parser("certify", help="certified and exhibited road-averaged bias per condition")
    _input_args(c, required=False)  # required unless --study names them
    c.add_argument("--study", metavar="MODELS.toml",
                   help="certify every model a models study lists ([inputs] captures and conditions, "
                        "[[models]] path and, unless .onnx, arch, [certify]) instead of --model/--arch/--captures; "
                        "one result of every model's cases (docs/scale.md)")
    c.add_argument("--allow-code", action="append", metavar="FILE.py|MODULE",
                   help="with --study: a .py file or module whose torch classes the study may name as "
                        "an arch (repeat for each); a torch class from any other is refused, since "
                        "loading it runs the code (docs/models.md)")
    _bound_args(c)
    c.add_argument("--workers", type=int, default=None,
                   help="processes certifying cases side by side, one thread each (default 1); "
                        "with --scheduler local, the local cluster's workers")
    c.add_argument("--scheduler", metavar="ADDRESS",
                   help="certify the (model, condition) cases on a dask.distributed cluster: "
                        "a scheduler address (tcp://host:8786), or 'local' for a local cluster of "
                        "--workers one-thread processes (needs the dask extra; default: no cluster)")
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
    _cte_model_error_arg(c)

    b = sub.add_parser("bounds", help="write per-pose, per-piece bounds to an .npz")
    _input_args(b)
    _bound_args(b)
    b.add_argument("--out", required=True, help="the .npz to write")

    add_demo(sub)
    c.set_defaults(func=cmd_certify)
    b.set_defaults(func=cmd_bounds)


def add_demo(sub) -> None:
    """demo (also what ``report STUDY`` runs first)."""
    d = sub.add_parser("demo", help="build (or reuse) the default study and print its table")
    d.add_argument("--study", default="highway", help="a study name from studies/ or a .toml path "
                   "(default highway, which ships pre-built; synthetic is the analytic stand-in)")
    d.add_argument("--drive", action="store_true",
                   help="drive the witnesses of every case that is not certified (world studies; "
                        "about a minute per witness on the highway)")
    d.add_argument("--cte", action="store_true",
                   help="also certify the cross-track error of every case through the closed loop "
                        "(world studies; no T_cl; 1-3 minutes a case, the models cached)")
    _cte_model_error_arg(d)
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
    d.set_defaults(func=cmd_demo)


def _certify(network, captures, inputs, conditions, options, args, parts: Path | None):
    """The study's StudyResult (finished cases kept in ``parts``, so a rerun resumes)."""
    from ..certification.run import run_study

    return run_study(network, captures, options, conditions=conditions, inputs=inputs,
                     checkpoint=parts, log=_log(args), progress=not args.quiet and sys.stderr.isatty(),
                     stages=args.verbose > 0)


def _confirm(result, built, out, args, student=None):
    """The result with the witnesses of its cases driven (each case's ``driven``)."""
    import tempfile

    from ..closedloop.cases import drive_witnesses

    parts = _parts(out, ".drive") or Path(tempfile.gettempdir()) / f"sensopt-drive-{built.config.name}"
    return drive_witnesses(result, built, parts, _log(args), student)


def _cte(result, built, args, student=None):
    """The result with the CTE criterion of every non-vacuous case (``cte``, ``lap_mean_calibrated``)."""
    from ..closedloop.cases import certify_cte_cases, cte_cache
    from ..closedloop.cte import CteOptions

    # the identified models are a cache, kept between runs
    return certify_cte_cases(result, built, CteOptions(model_error=args.cte_model_error or "validated"), cte_cache(),
                             _log(args), student)


def cmd_certify(args) -> int:
    _check_cte_model_error(args)
    if args.study:
        return _certify_models_study(args)
    if args.allow_code:
        raise ValueError("--allow-code is for --study (a study file's torch classes); --arch names "
                         "the class to import itself")
    missing = [f"--{k}" for k in ("model", "captures") if getattr(args, k) is None]
    if missing:
        raise ValueError(f"certify needs {', '.join(missing)} (or --study MODELS.toml)")
    options = _options(args)
    network, captures, inputs, conditions = _load_inputs(args)
    out = _out_path(args)
    loop = None
    if args.closed_loop:
        from ..core.params import TEXT_CAP, read_input_text
        from ..core.storage import load_json_text

        # a FIFO, a device or an oversized file is refused before reading, with its reason
        text = read_input_text(args.closed_loop, "closed-loop record", TEXT_CAP,
                               lambda problem: ValueError(f"--closed-loop {args.closed_loop}: {problem}"))
        try:
            loop = load_json_text(text, args.closed_loop)
        except ValueError as exc:
            raise ValueError(f"--closed-loop {exc}") from None
        try:
            loop["cases"]
        except (KeyError, TypeError, IndexError):
            raise ValueError(f"--closed-loop {args.closed_loop}: not a closed-loop record "
                             f"(closedloop.json of a world study)") from None
    from ..closedloop.cases import join_closed_loop, world_study_of

    built, student = world_study_of(args.drive, network, captures, options.stride) if args.drive else (None, None)
    cte_built, cte_student = (world_study_of(args.cte, network, captures, options.stride, "--cte") if args.cte
                              else (None, None))
    if built is not None and loop is None:
        loop = built.closed_loop
    if cte_built is not None and loop is None:
        loop = cte_built.closed_loop
    cpu0 = _cpu_times()
    result = _certify(network, captures, inputs, conditions, options, args, _parts(out))
    _stage_total(args, result.cases, cpu0)
    study = built or cte_built
    if study is not None:  # the world study the network and captures belong to (report reads it)
        result = result.with_study(study.config.name)
    result = join_closed_loop(result, loop)
    if built is not None:
        result = _confirm(result, built, out, args, student)
    if cte_built is not None:
        result = _cte(result, cte_built, args, cte_student)
    with _tables_to(args):
        _print_tables(result.cases, classes=True)
    return _finish(args, out, result, [_parts(out), _parts(out, ".drive")])


def _certify_models_study(args) -> int:
    """certify --study: every model of a models study, the cases side by side."""
    from dataclasses import replace

    from ..captures import Preprocess, read_captures
    from ..certification.run import run_models
    from ..results.checks import FrozenMap
    from ..family import require_frames_match
    from ..network.load import load_model
    from ..network.model import Network
    from ..core.provenance import file_sha256, model_record
    from ..study.studies import load_models_study

    given = [f"--{k.replace('_', '-')}" for k in ("model", "arch", "captures", "preprocess", "conditions",
                                                   "closed_loop", "drive", "cte") if getattr(args, k)]
    if given:
        raise ValueError(f"certify --study: {', '.join(given)} cannot be combined with a models study "
                         "(it names its inputs)")
    study = load_models_study(args.study, allow_code=args.allow_code or ())
    arch_files = [p for _, _, arch in study.models if (p := _arch_file(arch))]
    _guard(args, [("the study's captures", study.captures)]
           + ([("the study's preprocess", study.preprocess)] if study.preprocess else [])
           + [(f"the study's model {name}", path) for name, path, _ in study.models]
           + [("the study's arch", p) for p in arch_files])
    options = _options(args, study.certify)  # the study's [certify], --config, then the flags
    pre = Preprocess.from_toml(study.preprocess) if study.preprocess else None
    captures = read_captures(study.captures, preprocess=pre)
    cap_inputs = {"path": str(study.captures), "sha256": captures.sha256,
                  "preprocess": None if pre is None else repr(pre)}
    shared = {"captures": cap_inputs}
    if study.preprocess:
        shared["preprocess"] = {"path": str(study.preprocess), "sha256": file_sha256(study.preprocess)}
    models = []
    for name, path, arch in study.models:
        net, source = load_model(path, arch)
        net = Network(net.layers, net.input_shape, name)
        require_frames_match(captures.frame_shape, net)
        if source.get("format") == "onnx":  # the file's own float32 graph at the family's ends
            from ..family import ends
            from ..network.onnx_reader import check_float32

            check_float32(path, ends(captures))
        models.append((net, {"model": model_record(path, net, source, name=name), **shared}))
    out = _out_path(args)
    cpu0 = _cpu_times()
    result = run_models(models, captures, options,
                        conditions=list(study.conditions) if study.conditions else None,
                        checkpoint=_parts(out), log=_log(args),
                        progress=not args.quiet and sys.stderr.isatty(), stages=args.verbose > 0)
    _stage_total(args, result.cases, cpu0)
    # the study file is recorded, not keyed: adding a model to it keeps the finished cases
    prov = dict(result.provenance)
    prov["inputs"] = {**prov["inputs"], "study": {"config": str(study.path), "config_sha256": file_sha256(study.path)}}
    result = replace(result, provenance=FrozenMap(prov))
    with _tables_to(args):  # the classes asked for by name are shown, not only Table 1's three
        _print_tables(result.cases, classes=bool(args.profiles))
    return _finish(args, out, result, [_parts(out)])


def _arch_file(arch) -> Path | None:
    """The file an architecture names (a .toml, or file.py of file.py:Class), if one exists."""
    if not isinstance(arch, str):
        return None
    head = arch.split(":", 1)[0]
    return Path(head) if head.endswith((".toml", ".py")) and Path(head).exists() else None


def cmd_bounds(args) -> int:
    import json

    from ..bounds import bound_family
    from ..bounds.margin import MARGIN_RULE
    from ..bounds.piecewise import PreparedNetwork
    from ..certification.spec import study_spec
    from ..family import make_family
    from ..core.names import safe_text
    from ..core.provenance import provenance
    from ..core.storage import OutputError, save_fallback, write_npz

    out = Path(args.out)
    o = _options(args)
    network, captures, inputs, conditions = _load_inputs(args)
    caps = captures.select(stride=o.stride, conditions=conditions)
    dev = _device(o.device)
    net = network.to(device=dev)
    prep = PreparedNetwork.of(net)
    spec = study_spec(o, caps, prep, o.tol, None)  # pieces and batch checked as a study's
    arrays = {}
    for name in caps.condition_names:
        family = make_family(*caps.segment(name), name, device=dev)
        t0 = time.perf_counter()
        pb = bound_family(net, family, spec.pieces, spec.method, batch=spec.batch,
                          progress=not args.quiet and sys.stderr.isatty(), prepared=prep)
        for k, v in pb.to_arrays().items():
            arrays[f"{name}/{k}"] = v
        if not args.quiet:
            print(f"{safe_text(name)}: {caps.P} poses x {spec.pieces} pieces in "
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

        tag = hashlib.sha256(record.encode()).hexdigest()[:12]
        raise save_fallback(str(exc), "bounds", tag, lambda f: np.savez_compressed(f, **arrays),
                            suffix=".npz") from None
    print(f"wrote {out}")
    return 0


#: the top-level fields of a demo's result, in the order it writes them
DEMO_KEYS = ("schema_version", "kind", "what", "notes", "tol", "study", "cases", "provenance")


def cmd_demo(args) -> int:
    """Build or reuse a study, certify every student on its captures, print Table 1."""
    import copy

    from ..closedloop.cases import join_closed_loop
    from ..core.provenance import file_sha256
    from ..results.checks import FrozenMap
    from ..results.records import StudyResult
    from ..study.studies import build_study, load_study, results_root

    _check_cte_model_error(args)
    config = load_study(args.study)
    out = _out_path(args) if args.out else results_root() / f"demo-{config.name}.json"
    names = [s.name for s in getattr(config.spec, "students", ())] if out else []
    made = [(f"the resume folder of {name}", _parts(out, f".{name}"), True) for name in names]
    if not args.out:  # the default result (main checked the folders of a given --out)
        made += [("the default result", out, False), ("the resume folder", _parts(out), True),
                 ("the drive folder", _parts(out, ".drive"), True)]
    _guard(args, [("the study", config.path)], made)
    options = _options(args, config.certify)  # the study's [certify] table, then the flags
    built = build_study(config, log=_log(args) or (lambda m: None))
    _guard(args, [("the study's captures", built.captures_path)]
           + [(f"the study's student {name or 'model'}", path) for name, path, _ in
              (built.students or (("", built.model_path, built.arch),))])
    captures = built.captures()
    if args.workers is None and options.workers == _defaults().workers:  # the cores, one a condition
        options = options.replace(workers=max(1, min(os.cpu_count() or 1, len(captures.condition_names) + 1)))
    kind = ("synthetic stand-in for the built-in world; see README" if config.kind == "synthetic"
            else f"built-in world, route {config.spec.route}")
    print(f"study {config.name}: {captures.P} poses ({kind})")
    parts, runs = [], []
    cpu0 = _cpu_times()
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
        runs.append(_certify(network, captures, inputs, None, options, args, part))
        parts.append(part)
    _stage_total(args, [c for r in runs for c in r.cases], cpu0)
    prov = copy.deepcopy(dict(runs[0].provenance))  # the parameters are the same for every student
    if len(runs) > 1:
        prov["inputs"]["models"] = [r.provenance["inputs"]["model"] for r in runs]
        prov["inputs"].pop("model")
        prov["inputs"].pop("network", None)
    result = StudyResult(cases=tuple(c for r in runs for c in r.cases), tol=runs[0].tol, provenance=FrozenMap(prov),
                         what=runs[0].what, study=config.name, notes=runs[0].notes, keys=DEMO_KEYS)
    result = join_closed_loop(result, built.closed_loop)
    if args.drive:
        if config.kind != "world":
            raise ValueError(f"--drive needs a world study; {config.name} is {config.kind}")
        result = _confirm(result, built, out, args)
    if args.cte:
        if config.kind != "world":
            raise ValueError(f"--cte needs a world study; {config.name} is {config.kind}")
        result = _cte(result, built, args)
    with _tables_to(args):
        _print_tables(result.cases, classes=False)
    return _finish(args, out, result, parts + [_parts(out, ".drive")])
