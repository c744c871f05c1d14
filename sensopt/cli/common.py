"""What every command shares: the option flags and the one options record they build, the
input loaders, logging, where results are written and the exit codes."""
from __future__ import annotations

import argparse
import logging
import os
import re
import sys
from pathlib import Path


def _tolerance_args(p: argparse.ArgumentParser) -> None:
    from ..vehicle import defaults as d

    g = p.add_argument_group("tolerance inputs (defaults: the seed paper's Tesla Model 3 at 20 mph)")
    g.add_argument("--wheelbase", type=float, help=f"m (default {d.WHEELBASE_M})")
    g.add_argument("--vehicle-width", type=float, help=f"m, mirrors included (default {d.VEHICLE_WIDTH_M})")
    g.add_argument("--lane-width", type=float, help=f"m (default {d.LANE_WIDTH_M})")
    g.add_argument("--speed", type=float, help=f"m/s (default {d.SPEED_MS} = 20 mph)")
    g.add_argument("--t-cl", type=float, help=f"closed-loop reaction horizon, s (default {d.T_CL_S})")
    g.add_argument("--delta-max-deg", type=float, help=f"steering limit, deg (default {d.DELTA_MAX_DEG:g})")


def _defaults():
    from ..certification.options import DEFAULTS

    return DEFAULTS


def _bound_args(p: argparse.ArgumentParser) -> None:
    from ..certification.options import METHODS

    D = _defaults()
    p.add_argument("--pieces", type=int, help=f"equal pieces of s in [0,1] per pose (default {D.pieces})")
    p.add_argument("--method", choices=list(METHODS),
                   help="crown: backward bounds (tight); forward: cheaper forward-only bounds; "
                        "fast: forward's hidden-layer bounds with crown's output pass (for wide "
                        "networks; never looser than forward); "
                        f"alpha: crown with the output's lower ReLU slopes optimised (never looser); "
                        "auto_lirpa_crown, auto_lirpa_alpha: auto_LiRPA's CROWN and alpha-CROWN "
                        "with our margin (optional, see docs/bounds.md) "
                        f"(default {D.method})")
    p.add_argument("--device", help=f"cpu, cuda, cuda:N or auto (default {D.device})")
    p.add_argument("--batch", type=int,
                   help="(pose, piece) pairs bounded together (default: sized to the network)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or log lines")


def _criterion_args(p: argparse.ArgumentParser) -> None:
    from ..criterion.profile import SOLVERS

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
_OPTION_FLAGS = ("pieces", "stride", "method", "device", "batch", "workers", "scheduler", "profiles", "gap",
                 "window", "max_pieces", "time_limit", "solver", "check_solvers", "exact")


_TOLERANCE_FLAGS = ("wheelbase", "vehicle_width", "lane_width", "speed", "t_cl", "delta_max_deg")


def _options(args, base=None):
    """The run's CertifyOptions: ``base`` (the defaults, or a study's [certify] table), then
    ``--config``, then every flag given on the command line; a bad value names its flag."""
    from ..certification.options import CertifyOptions
    from ..core.params import ParameterError

    o = base if base is not None else CertifyOptions()
    if getattr(args, "config", None):
        o = CertifyOptions.from_toml(args.config, o)
    changes = {name: getattr(args, name) for name in _OPTION_FLAGS if getattr(args, name, None) is not None}
    if getattr(args, "no_refine", None):
        changes["refine"] = False
        unused = [f"--{k.replace('_', '-')}" for k in ("gap", "max_pieces") if k in changes]
        if unused:  # branch and bound's stopping rules, and --no-refine turns it off
            raise ParameterError(f"{' and '.join(unused)} {'steer' if len(unused) > 1 else 'steers'} branch "
                                 "and bound, which --no-refine turns off: give one or the other")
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


def _input_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--model", required=required,
                   help="an ONNX file (.onnx, needs no --arch) or a state dict (.pth/.pt, read "
                        "with weights_only=True)")
    p.add_argument("--arch",
                   help="a state dict's architecture: a preset (s_clear_84x28, s_mixed_84x28, ...), "
                        "'student:c=8,16,16;fc=32[;k=5,5,3;s=2,2,2;in=3x28x84]', a .toml file, or a "
                        "torch class 'package.module:Class' or 'file.py:Class[@CxHxW]' (imported, "
                        "built with no arguments and traced; @CxHxW unless it has input_shape)")
    p.add_argument("--captures", required=required, help="an .npz or a folder of PNGs (see README)")
    p.add_argument("--preprocess", help="a preprocess .toml for PNG folders (crop_rows, crop_cols, size)")
    p.add_argument("--conditions", help="comma-separated condition names (default: all, plus the vacuous clear row)")
    p.add_argument("--stride", type=int, help="use every stride-th pose (default 1)")


FAIL_ON = ("inconclusive", "violated", "never")


def _result_args(p) -> None:
    p.add_argument("--csv", help="also write the flat table (one row per case and class; pandas reads it as is)")
    p.add_argument("--fail-on", choices=FAIL_ON, default="inconclusive",
                   help="exit 1 on a violated case and 3 on an inconclusive or timed-out one (inconclusive, "
                        "the default), only 1 (violated), or always 0 (never); bad input exits 2")


def _device(name: str) -> str:
    from ..core.params import device

    return device(name)


def _load_inputs(args):
    from ..captures import Preprocess, read_captures
    from ..family import require_frames_match
    from ..network.load import load_model
    from ..core.provenance import file_sha256, model_record

    network, source = load_model(args.model, args.arch)
    pre = Preprocess.from_toml(args.preprocess) if args.preprocess else None
    captures = read_captures(args.captures, preprocess=pre)
    require_frames_match(captures.frame_shape, network)
    if source.get("format") == "onnx":  # the file's own float32 graph at the family's ends
        from ..family import ends
        from ..network.onnx_reader import check_float32

        check_float32(args.model, ends(captures))
    inputs = {
        "model": model_record(args.model, network, source),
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


def _cpu_times() -> tuple:
    """(this process's CPU seconds, its finished children's): where a certification begins."""
    import time

    try:
        import resource
    except ImportError:  # not on this system (Windows): the children's are not known
        return time.process_time(), None
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time(), kids.ru_utime + kids.ru_stime


def _stage_total(args, cases, cpu0: tuple) -> None:
    """With -v: one line of the stage times summed over ``cases`` (as their records hold
    them) and the CPU seconds spent since ``cpu0`` (:func:`_cpu_times`), in this process and
    in the child processes (the workers) that have ended."""
    log = _log(args)
    if not log or not args.verbose:
        return
    from ..core.timing import add_stages, format_stages

    stages = [c.other.get("timings", {}).get("stages") for c in cases]
    n = sum(s is not None for s in stages)
    own, kids = (now - then if then is not None else None for now, then in zip(_cpu_times(), cpu0))
    cpu = f"CPU {own:.1f} s in this process"
    if kids is not None and kids >= 0.05:  # the workers (and any other child) that have ended
        cpu += f", {kids:.1f} s in child processes ({own + kids:.1f} s in all)"
    log(f"stages, {n} case(s): {format_stages(add_stages(stages))}; {cpu}")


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


def _parts(out: Path | None, tag: str = "") -> Path | None:
    return out.with_name(out.name + tag + ".parts") if out else None


#: the files sensopt writes in a resume folder: a case ``KEY.json`` (16 hex digits,
#: certification.run._case_key), a drive ``drive-KEY.json`` (20, closedloop.confirm's drive
#: identity; core.cache names both), and the temporary file of either that a killed write
#: leaves (storage.write_atomic)
_KEY = r"(?:[0-9a-f]{16}|drive-[0-9a-f]{20})\.json"
_PART = re.compile(rf"{_KEY}|\.{_KEY}\.[a-z0-9_]+\.tmp")


def _drop_parts(folder: Path | None) -> None:
    """A finished run's resume folder: its part files go, then the folder if that emptied
    it; a file sensopt did not write stays, with the folder, and the log says so."""
    from ..core.names import safe_text

    if folder is None or folder.is_symlink() or not folder.is_dir():
        return
    kept = []
    for f in sorted(folder.iterdir()):
        if _PART.fullmatch(f.name) and f.is_file() and not f.is_symlink():
            f.unlink()
        else:
            kept.append(f.name)
    if kept:
        logging.getLogger("sensopt").warning(
            f"kept {safe_text(str(folder))}: it holds {len(kept)} file(s) sensopt did not write "
            f"({', '.join(safe_text(k) for k in kept[:3])}{', ...' if len(kept) > 3 else ''}); its parts are removed")
    else:
        folder.rmdir()


#: argparse dest -> the name an error gives a path the command reads; a value is a path, or
#: one whose part before the first ':' is (--arch file.py:Class, --profile RESULT.json:CASE:CLASS)
_INPUTS = {"model": "--model", "arch": "--arch", "captures": "--captures", "preprocess": "--preprocess",
           "config": "--config", "study": "--study", "closed_loop": "--closed-loop", "drive": "--drive",
           "cte": "--cte", "source": "the source", "result": "the result", "name": "the study",
           "profile": "--profile", "against": "--against"}
#: argparse dest -> flag, of the files and the folders a command writes
_OUTPUT_FILES = {"out": "--out", "csv": "--csv", "plot": "--plot"}
_OUTPUT_FOLDERS = {"to": "--to", "into": "--into"}


def _input_path(value) -> Path | None:
    if not isinstance(value, str) or not value or value == "-":
        return None
    for candidate in (value, value.split(":", 1)[0]):
        if candidate and os.path.exists(candidate):
            return Path(candidate)
    return None


def _run_files(args) -> tuple[list, list]:
    """(outputs as (label, path, is_folder), inputs as (label, path)) the flags name; for a
    certify or demo run with --out, its resume folders too."""
    inputs = [(label, p) for dest, label in _INPUTS.items() if (p := _input_path(getattr(args, dest, None)))]
    outputs = [(label, Path(v), False) for dest, label in _OUTPUT_FILES.items()
               if isinstance(v := getattr(args, dest, None), str) and v != "-"]
    outputs += [(label, Path(v), True) for dest, label in _OUTPUT_FOLDERS.items()
                if isinstance(v := getattr(args, dest, None), str)]
    out = _out_path(args) if getattr(args, "command", None) in ("certify", "demo") else None
    if out is not None:
        outputs += [("the resume folder", _parts(out), True), ("the drive folder", _parts(out, ".drive"), True)]
    return outputs, inputs


def _guard(args, inputs=(), outputs=()) -> None:
    """Refuse, before any work, a run that would write over one of its inputs (the same file
    after resolving links), write one output over another, or write to a path that is not a
    regular file or new (folders: not a real folder or new): the paths its flags name and
    ``inputs`` / ``outputs`` a command found later (a study's files, a default path). The
    inputs are also protected from every later write of the command (storage.protect)."""
    from ..core.storage import check_run_files, protect

    outs, ins = _run_files(args)
    ins += [(label, Path(p)) for label, p in inputs]
    outs += [o for o in ((label, Path(p), folder) for label, p, folder in outputs) if o not in outs]
    check_run_files(outs, ins)
    for label, p in ins:
        protect(label, p)


def _print_tables(cases: list, classes: bool) -> None:
    """Table 1 with the columns the cases support, then the summary or the class table."""
    from ..report.tables import print_tables

    print_tables(cases, classes)


def _out_path(args) -> Path | None:
    """``--out`` as a path; None for none or ``-`` (standard output, no resume parts)."""
    return Path(args.out) if args.out and args.out != "-" else None


def _tables_to(args):
    """Tables go to stdout, or to stderr when the JSON does (``--out -``)."""
    from contextlib import nullcontext

    return _stdout_to_stderr() if getattr(args, "out", None) == "-" else nullcontext()


def _finish(args, out: Path | None, result, parts: list) -> int:
    """Write the result (a StudyResult: a file, or stdout for ``--out -``) and ``--csv``; the
    exit code. A result that cannot be written where asked is kept in a fallback file (exit 2)."""
    import hashlib

    from ..core.storage import OutputError, json_text, save_fallback, write_text

    # a file records its input paths relative to itself (read from any folder); stdout, the working folder's
    text = json_text((result.located(out) if out and args.out != "-" else result).to_dict())
    tag = hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]
    if args.out == "-":
        _to_stdout(text, tag)
    elif out:
        try:
            write_text(out, text)
        except OutputError as exc:  # the result is computed (and its parts kept): keep it
            raise save_fallback(str(exc), "result", tag, lambda f: f.write(text.encode("utf-8")),
                                suffix=".json") from None
        for p in parts:
            _drop_parts(p)
        print(f"wrote {out}")
    if getattr(args, "csv", None):
        _write_csv(args.csv, result)
    fail_on = getattr(args, "fail_on", "inconclusive")
    why = exit_reason(result.cases, fail_on)
    if why:  # with the tables: on stdout, or on stderr when the JSON is there
        print(why, file=sys.stderr if args.out == "-" else sys.stdout)
    return exit_code(result.cases, fail_on)


def _to_stdout(text: str, tag: str) -> None:
    """``--out -``: the result on standard output. A reader that went away (EPIPE) is not
    an error of ours (main); any other failed write (a full disk, an I/O error, a closed
    stdout) keeps the result in a fallback file and is one line naming it."""
    from ..core.storage import save_fallback

    try:
        if sys.stdout is None:
            raise OSError("standard output is closed")
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        raise
    except (OSError, ValueError) as exc:
        _silence_stdout()
        reason = (exc.strerror if isinstance(exc, OSError) else None) or str(exc) or type(exc).__name__
        raise save_fallback(f"cannot write the result to standard output: {reason}", "result", tag,
                            lambda f: f.write(text.encode("utf-8")), suffix=".json") from None


def _silence_stdout() -> None:
    """What is left in stdout's buffer goes to /dev/null, not to a failing write at exit."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def _write_csv(path, result) -> None:
    from ..core.storage import write_text

    write_text(path, result.to_csv())
    print(f"wrote {path}", file=sys.stderr)


def _decisions(cases: list) -> list:
    """(case name, its verdicts: the lap-mean one and the CTE one when it has one) of every
    case that is not vacuous; ``cases``: CaseRecords, or records of their verdicts
    (``vacuous``, ``verdict``, ``cte.verdict``, ``model``, ``condition``)."""
    out = []
    for c in cases:
        if isinstance(c, dict):  # a case's JSON, or the part of it that decides
            vacuous, verdict, cte = c.get("vacuous"), c["verdict"], (c.get("cte") or {}).get("verdict")
            name = f"{c.get('model', '?')}/{c.get('condition', '?')}"
        else:
            vacuous, verdict, cte = c.vacuous, c.verdict, c.cte.verdict if c.cte is not None else None
            name = c.name
        if not vacuous:
            out.append((name, {verdict} | ({cte} if cte is not None else set())))
    return out


def exit_code(cases: list, fail_on: str = "inconclusive") -> int:
    """0 certified, 1 a case violated, 3 a case inconclusive or timed out (see EXIT_CODES);
    a case's CTE verdict counts as well as its lap-mean one. ``cases``: CaseRecords (or
    records of their verdicts: ``vacuous``, ``verdict``, ``cte.verdict``). ``fail_on``:
    ``inconclusive`` (1 and 3), ``violated`` (only 1), ``never`` (always 0)."""
    from ..core.verdict import INCONCLUSIVE, TIMEOUT, VIOLATED

    if fail_on == "never":
        return 0
    verdicts = set().union(*(v for _, v in _decisions(cases)))
    if VIOLATED in verdicts:
        return 1
    if fail_on == INCONCLUSIVE and verdicts & {INCONCLUSIVE, TIMEOUT}:
        return 3
    return 0


def exit_reason(cases: list, fail_on: str = "inconclusive") -> str | None:
    """The line that says why :func:`exit_code` is not 0 (None when it is): the exit code and
    the cases that make it, e.g. ``exit 1: violated: clear-trained/fog, clear-trained/night``."""
    from ..core.names import safe_text
    from ..core.verdict import INCONCLUSIVE, TIMEOUT, VIOLATED

    code = exit_code(cases, fail_on)
    if code == 0:
        return None
    if code == 1:
        names = [n for n, v in _decisions(cases) if VIOLATED in v]
        why = "violated (a witness leaves the tolerance, or the lane for a CTE verdict)"
        relax = "--fail-on never exits 0"
    else:
        names = [n for n, v in _decisions(cases) if v & {INCONCLUSIVE, TIMEOUT}]
        why = "not decided (inconclusive or timeout)"
        relax = "--fail-on violated exits 0 for these"
    shown = ", ".join(safe_text(n) for n in names[:12]) + (f" and {len(names) - 12} more" if len(names) > 12 else "")
    return f"exit {code}: {len(names)} case{'s' if len(names) != 1 else ''} {why}: {shown} ({relax})"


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


def _write_record(args, what: str, record: dict, inputs: dict, parameters: dict) -> None:
    from ..core.provenance import provenance
    from ..core.storage import write_json

    if args.out:
        write_json(args.out, {"what": what, **record, "provenance": provenance(inputs, parameters)})
        print(f"wrote {args.out}")


EXIT_CODES = {0: "every non-vacuous case certified (or --fail-on never)",
              1: "a case violated: a witness the network evaluates leaves tol (or the lane)",
              2: "bad input, an unwritable output or a back end that gave no answer (one line on stderr)",
              3: "a case inconclusive or timed out, none violated",
              130: "interrupted (finished cases are kept; a rerun resumes)"}
