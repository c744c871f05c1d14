"""The ``sensopt`` command line, one module per family of commands:

    certify.py      certify, bounds, demo            (a network or a study, certified)
    results.py      show, report, verify             (a saved certificate, read back or re-derived)
    export.py       export                           (a certified piece as ONNX + VNN-LIB)
    sensitivity.py  window, sweep, whatif            (verdicts under other tolerance inputs)
    world.py        world build|calibrate|drive|strengths   (the built-in world)
    common.py       the option flags and CertifyOptions they build, loaders, logging, outputs,
                    exit codes

Each family module adds its parsers (``add_parsers``) and names its command function
(``set_defaults(func=...)``); :func:`main` parses, configures logging, refuses an
output that is unwritable, special or one of the run's inputs before any work
(:func:`~sensopt.cli.common._guard`) and turns every one-line error into exit code 2.
Families are imported when the parser is built; the heavy libraries (torch, casadi,
highspy, matplotlib) only inside the commands that use them.
"""
from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..core.workers import passive_openmp
from . import certify, export, results, sensitivity, world
from .common import EXIT_CODES, FAIL_ON, _configure_logging, _guard, _load_inputs, _options, exit_code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sensopt",
        description="Prove, or refute with a witness, that a steering network keeps its lane "
                    "under a clear-to-condition disturbance family.",
        epilog="exit codes: " + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items()))
    parser.add_argument("--version", action="version", version=f"sensopt {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log lines: each case's stage times and their total with the CPU "
                             "seconds (-vv: debugging detail); before the command")
    parser.add_argument("-q", dest="log_quiet", action="store_true",
                        help="warnings and errors only (as every command's --quiet); before the command")
    sub = parser.add_subparsers(dest="command", required=True)
    for family in (certify, sensitivity, world, results, export):
        family.add_parsers(sub)
    return parser


def main(argv=None) -> int:
    """The command line; returns the exit code (see :data:`EXIT_CODES`)."""
    passive_openmp()  # before any command imports torch
    from ..core.errors import SensoptError
    from ..core.names import safe_text
    from ..core.storage import protecting

    args = build_parser().parse_args(argv)
    _configure_logging(args)
    try:
        with protecting():  # no write of this command replaces one of its inputs
            _guard(args)  # an output that is an input, another output or no regular file: before any work
            return args.func(args)
    except (SensoptError, ValueError, FileNotFoundError) as exc:
        print(f"sensopt: error: {safe_text(exc)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (sensopt show ... | head): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("sensopt: interrupted; finished cases are kept and a rerun resumes from them",
              file=sys.stderr)
        return 130


__all__ = ["EXIT_CODES", "FAIL_ON", "build_parser", "exit_code", "main", "_load_inputs", "_options"]
