"""Commands that read a saved certificate: ``show`` (its tables again), ``report`` (the
report folder with its figures; a study name stands for its certificate) and ``verify``
(the certificate re-derived from its hash-checked inputs)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import FAIL_ON, _guard, _log, _print_tables, _stdout_to_stderr, _write_csv, exit_code, exit_reason
from .certify import add_demo, cmd_demo


def add_parsers(sub) -> None:
    """report, show, verify."""
    r = sub.add_parser("report", help="a report folder: Markdown, a self-contained HTML page and the "
                                      "seed paper's figures, drawn from a result's own data")
    r.add_argument("source", help="a result JSON, or a study name (its certificate, certified first if needed)")
    r.add_argument("--to", help="the folder to write (default: RESULT-report next to the result)")
    r.add_argument("--trust-edited", action="store_true",
                   help="read a result that does not match its integrity digest")
    r.add_argument("--cte", action="store_true",
                   help="for a study name: certify with the CTE criterion too (demo --cte; minutes a case), "
                        "so the report draws the CTE along the lap")
    r.add_argument("--captures", metavar="FILE",
                   help="the captures the result was certified on (sha256 checked), for the family strip "
                        "and the route figure of a result with no built-in study")
    r.add_argument("--model", metavar="FILE",
                   help="the model of a one-model result (sha256 checked), so the route figure shows the "
                        "per-pose deviation; its captures are --captures or the ones the result records")
    r.add_argument("--arch", help="--model's architecture, when the result records none")
    r.add_argument("--quiet", action="store_true")
    s = sub.add_parser("show", help="reprint a saved result: Table 1, the class table, the CTE table")
    s.add_argument("result", help="a result JSON (certify --out, demo)")
    s.add_argument("--csv", help="also write the flat table (one row per case and class) here")
    s.add_argument("--json", action="store_true", help="print the result's JSON (verified) instead of tables")
    s.add_argument("--trust-edited", action="store_true",
                   help="read a result that does not match its integrity digest")
    s.add_argument("--fail-on", choices=FAIL_ON, default="inconclusive",
                   help="exit code from the saved verdicts, as certify's (default inconclusive)")
    v = sub.add_parser("verify", help="re-derive a saved certificate from its hash-checked inputs (every "
                                      "bound, the criterion, every witness replayed) and say in one line "
                                      "whether it stands: exit 0 it stands, 1 it does not, 2 bad input")
    v.add_argument("result", help="a result JSON (certify --out, demo)")
    v.add_argument("--model", help="the model file, when it moved from where the result records it "
                                   "(sha256 checked; a one-model result)")
    v.add_argument("--arch", help="its architecture, when the result records none (a one-model result)")
    v.add_argument("--captures", help="the captures, when they moved (sha256 checked)")
    v.add_argument("--trust-edited", action="store_true",
                   help="re-derive a result that does not match its integrity digest")
    v.add_argument("--quiet", action="store_true", help="no log lines; the verdict line only")
    r.set_defaults(func=cmd_report)
    s.set_defaults(func=cmd_show)
    v.set_defaults(func=cmd_verify)


def cmd_verify(args) -> int:
    """Re-derive a certificate: one line, exit 0 when it stands, 1 when it does not."""
    from ..export.rederive import verify

    v = verify(args.result, model=args.model, arch=args.arch, captures=args.captures,
               trust_edited=args.trust_edited, log=_log(args))
    print(v.line())
    return 0 if v.stands else 1


def cmd_show(args) -> int:
    """Reprint a saved certificate; nothing is evaluated (no torch)."""
    from ..core.names import safe_text
    from ..results.records import read_result

    result = read_result(args.result, trust_edited=args.trust_edited)
    if args.json:
        import json

        print(json.dumps(result.to_dict(), indent=1))
    else:
        p = result.parameters
        print(f"{args.result}: {len(result.cases)} cases, tol {result.tol:.6g}"  # the file's text escaped
              + (f", study {safe_text(result.study)}" if result.study else "")
              + (f", {safe_text(p.get('pieces'))} pieces, method {safe_text(p.get('method'))}" if p else ""))
        for note in (p.get("option_notes") if p else None) or ():  # what the run said of its options
            print(f"note: {safe_text(note)}")
        _print_tables(result.cases, classes=True)
    if args.csv:
        _write_csv(args.csv, result)
    why = exit_reason(result.cases, args.fail_on)
    if why and not args.json:  # --json prints the JSON alone
        print(why)
    return exit_code(result.cases, args.fail_on)


def cmd_report(args) -> int:
    """The report folder of a result (or of a study's certificate)."""
    from ..report.pages import write_report
    from ..results.records import read_result

    if args.cte and Path(args.source).exists():  # --cte certifies a study first; a result file is as it is
        raise ValueError(f"--cte is for a study name (certify it with the CTE criterion first); "
                         f"{args.source} is a result file: certify --cte STUDY makes one with CTE records")
    src = _source_file(args.source, args.quiet, cte=args.cte)
    folder = Path(args.to) if args.to else src.with_name(src.stem + "-report")
    _guard(args, [("the source", src)], [] if args.to else [("the report folder", folder, True)])
    result = read_result(src, trust_edited=args.trust_edited)
    built = _built_of(result)
    if args.captures or args.model:  # given: checked against the result's sha256
        captures, networks = _report_inputs(result, args)
    else:  # the result's own recorded captures, found relative to it, when it names no study
        networks = None
        captures, why = (None, None) if built else _recorded_captures(result)
        if why and not args.quiet:  # said, not dropped: the figures that need the frames are skipped
            print(f"note: {why}: figures that need the frames are skipped (--captures gives them)", file=sys.stderr)
    write_report(result, folder, built=built, captures=captures, networks=networks, how=REPORT_HOW)
    given = built is not None or captures is not None
    print(f"wrote {folder / 'report.md'} and {folder / 'report.html'}"
          + ("" if given else " (no study to read frames and networks from: the figures that need them are "
                              "skipped; --captures and --model give them)"))
    return 0


def _recorded_captures(result):
    """(captures, None) of a result's recorded captures file, found relative to the result
    (StudyResult.input_path) and checked against its sha256; (None, why) where it records none,
    the file is not there or is another one."""
    from ..captures import Preprocess, read_captures
    from ..core.names import safe_text
    from ..core.provenance import file_sha256

    inputs = result.provenance.get("inputs") or {}
    rec = inputs.get("captures") or {}
    path = result.input_path(rec.get("path") or rec.get("source"))
    if path is None or not rec.get("sha256"):
        return None, "the result records no captures file and sha256"
    if not path.is_file() and not path.is_dir():
        return None, f"captures {safe_text(str(path))} (as the result records them) not found"
    pre = None
    if rec.get("preprocess"):
        spec = inputs.get("preprocess") or {}
        ppath = result.input_path(spec.get("path"))
        if ppath is None or not ppath.is_file() or file_sha256(ppath) != spec.get("sha256"):
            return None, "the captures' preprocess spec is not recorded, not found or not the one certified"
        pre = Preprocess.from_toml(ppath)
    caps = read_captures(path, preprocess=pre)
    if caps.sha256 != rec["sha256"]:
        return None, f"captures {safe_text(str(path))}: sha256 is not the result's (another file)"
    return caps, None


#: what a skipped figure of ``sensopt report`` tells its reader to pass
REPORT_HOW = {"captures": "pass --captures FILE, the captures the result was certified on, to sensopt report",
              "network": "pass --model FILE (and --arch A if the result records none) to sensopt report"}


def _report_inputs(result, args) -> tuple:
    """(captures, {model: network}) for the report's figures from --captures and --model,
    each checked against the result's recorded sha256 (None, None without them)."""
    if args.arch and not args.model:
        raise ValueError("--arch is --model's architecture: pass --model FILE too")
    if not (args.captures or args.model):
        return None, None
    from ..core.names import safe_text
    from ..export.piece import load_inputs

    live = [c for c in result.cases if not c.vacuous] or list(result.cases)
    models = sorted({c.model for c in live})
    if args.model:
        if len(models) != 1:
            raise ValueError(f"--model: the result has {len(models)} models ({', '.join(map(safe_text, models))}); "
                             "--model is for a one-model result")
        network, captures, _ = load_inputs(result, live[0], model=args.model, arch=args.arch,
                                           captures=args.captures)
        return captures, {models[0]: network}
    return _checked_captures(result, args.captures), None


def _checked_captures(result, path):
    """The captures at ``path`` when their sha256 is the one the result records."""
    from ..captures import read_captures

    recorded = ((result.provenance.get("inputs") or {}).get("captures") or {})
    if recorded.get("preprocess"):
        raise ValueError(f"--captures {path}: the result's captures were preprocessed; pass --model too, "
                         "so the recorded preprocessing is read with them")
    caps = read_captures(path)
    if not recorded.get("sha256"):
        raise ValueError(f"--captures {path}: the result records no captures sha256 to check them against")
    if caps.sha256 != recorded["sha256"]:
        raise ValueError(f"--captures {path}: sha256 {caps.sha256[:16]}... is not the result's "
                         f"{recorded['sha256'][:16]}... (another file; pass the one that was certified)")
    return caps


def _source_file(source: str, quiet: bool, cte: bool = False) -> Path:
    """A result file, or for a study name its certificate (reused while the study's files
    and this sensopt's commit are unchanged, certified first otherwise, as demo does; with
    ``cte``, demo --cte: the CTE criterion too)."""
    src = Path(source)
    if src.exists():
        return src
    from ..study.studies import available_studies, results_root

    if source not in available_studies() and not source.endswith(".toml"):
        raise ValueError(f"{source}: neither a file nor a study name "
                         f"(studies: {', '.join(available_studies())})")
    src = results_root() / f"{Path(source).stem}-certificate{'-cte' if cte else ''}.json"
    if _certificate_current(src, source):
        if not quiet:
            print(f"using {src}: its inputs' hashes match the study (delete it to certify again)",
                  file=sys.stderr)
    else:
        if not quiet:
            print(f"certifying study {source} first (as `sensopt demo` does) -> {src}", file=sys.stderr)
        demo = _demo_parser().parse_args(["demo", "--study", source, "--out", str(src), "--fail-on", "never"]
                                         + (["--quiet"] if quiet else []) + (["--cte"] if cte else []))
        with _stdout_to_stderr(discard=quiet):
            cmd_demo(demo)
    return src


def _demo_parser():
    """A parser of ``demo``'s arguments alone (the command line's, without the others)."""
    parser = argparse.ArgumentParser(prog="sensopt")
    parser.set_defaults(verbose=0, log_quiet=False)
    add_demo(parser.add_subparsers(dest="command", required=True))
    return parser


def _built_of(result):
    """The built study a result certified (its captures' digest must match), or None."""
    from ..study.studies import StudyError, available_studies, build_study, load_study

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

    from ..core.provenance import file_sha256, git_commit
    from ..study.studies import build_study, load_study

    if not path.exists():
        return False
    from ..results.records import read_result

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
