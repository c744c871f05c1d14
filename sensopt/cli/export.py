"""``sensopt export``: a case of a saved certificate (or one piece of it) as ONNX + VNN-LIB,
for other verifiers, with a violated case's counterexample (docs/export.md)."""
from __future__ import annotations


def add_parsers(sub) -> None:
    """export."""
    e = sub.add_parser("export", help="a case of a result (every piece, an instances CSV, a violated case's "
                                      "counterexample) or one piece, as ONNX + VNN-LIB for other verifiers "
                                      "(alpha-beta-CROWN, Marabou, nnenum)")
    e.add_argument("result", help="a result JSON (certify --out, demo)")
    e.add_argument("--case", required=True,
                   help="the case as `sensopt show` prints it: MODEL/CONDITION (or CONDITION when one model has it)")
    e.add_argument("--pose", type=int, help="with --piece: export that one piece only; the pose, 0 to poses - 1 "
                                           "(after the result's stride). Without both: every pose and piece")
    e.add_argument("--piece", type=int,
                   help="with --pose: the uniform piece of s in [0, 1], 0 to pieces - 1 (the result's --pieces)")
    e.add_argument("--to", required=True, help="the folder to write (created if needed; a whole case needs a new "
                                               "or empty one, or --resume)")
    e.add_argument("--timeout", type=float, default=120.0,
                   help="a whole case: the seconds each instances.csv line gives a verifier (default 120)")
    e.add_argument("--resume", action="store_true",
                   help="a whole case: continue an earlier export of the same result and case in --to, keeping "
                        "the poses whose files still match their recorded sha256s")
    e.add_argument("--model", help="the checkpoint, when it moved from where the result records it (sha256 checked)")
    e.add_argument("--arch", help="its architecture, when the result records none or records a torch class "
                                  "(file.py:Class: given again here, since sensopt never imports code a "
                                  "result names)")
    e.add_argument("--captures", help="the captures, when they moved (sha256 checked)")
    e.add_argument("--float64", action="store_true",
                   help="write the graph in double instead of float32 (onnxruntime's CPU provider cannot run "
                        "its Conv; the widening is then the float64 one)")
    e.add_argument("--trust-edited", action="store_true",
                   help="read a result that does not match its integrity digest")
    e.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    import sys

    from ..export.piece import ExportError, export

    if (args.pose is None) != (args.piece is None):
        raise ExportError("--pose and --piece go together (one piece); give neither to export every piece of the case")
    if args.pose is None:
        return _whole_case(args)
    m = export(args.result, args.case, args.pose, args.piece, args.to, model=args.model, arch=args.arch,
               captures=args.captures, dtype="float64" if args.float64 else "float32",
               trust_edited=args.trust_edited)
    for f in m["files"].values():
        print(f"wrote {f['path']}")
    print(f"piece s in [{m['piece']['a']!r}, {m['piece']['b']!r}]: {m['property']['lo']!r} <= Y <= "
          f"{m['property']['hi']!r} (sensopt's bound on f widened by {m['widening']:.3g} for {m['dtype']}); "
          f"a verifier answering unsat on the .vnnlib re-proves it")
    if m.get("warning"):
        print(f"warning: {m['warning']}", file=sys.stderr)
    return 0


def _whole_case(args) -> int:
    import sys

    from ..export.case import export_case

    m = export_case(args.result, args.case, args.to, model=args.model, arch=args.arch, captures=args.captures,
                    dtype="float64" if args.float64 else "float32", timeout=args.timeout, resume=args.resume,
                    trust_edited=args.trust_edited, log=lambda line: print(line, file=sys.stderr))
    pieces = m["pieces_exported"]
    print(f"wrote {len(pieces)} pieces of {m['poses']} poses to {args.to}: instances.csv, onnx/ "
          f"({m['poses']} pose graphs, network.onnx, weights.data written once), vnnlib/, manifest.json")
    worst = max(pieces, key=lambda e: float("inf") if e["ratio"] is None else e["ratio"])
    print(f"{m['dtype']} widening: up to {max(e['widening'] for e in pieces):.3g}, at most "
          f"{worst['ratio'] if worst['ratio'] is not None else float('inf'):.3g}x a bound's width "
          f"(pose {worst['pose']} piece {worst['piece']})")
    for note in m.get("notes", []):
        print(f"note: {note}")
    cx = m.get("counterexample")
    if cx:
        print(f"case violated: counterexample at pose {cx['pose']} (s = {cx['s']:.6g}, deviation "
              f"{cx['deviation']:+.6g}, tol {cx['tol']:.6g}): {', '.join(cx['files'].values())}")
    for w in m.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    return 0
