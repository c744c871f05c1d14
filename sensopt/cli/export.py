"""``sensopt export``: one certified piece of a saved certificate as ONNX + VNN-LIB, for
other verifiers (docs/export.md)."""
from __future__ import annotations


def add_parsers(sub) -> None:
    """export."""
    e = sub.add_parser("export", help="one piece of a result as ONNX + VNN-LIB for other verifiers "
                                      "(alpha-beta-CROWN, Marabou, nnenum)")
    e.add_argument("result", help="a result JSON (certify --out, demo)")
    e.add_argument("--case", required=True,
                   help="the case as `sensopt show` prints it: MODEL/CONDITION (or CONDITION when one model has it)")
    e.add_argument("--pose", type=int, required=True, help="the pose, 0 to poses - 1 (after the result's stride)")
    e.add_argument("--piece", type=int, required=True,
                   help="the uniform piece of s in [0, 1], 0 to pieces - 1 (the result's --pieces)")
    e.add_argument("--to", required=True, help="the folder to write (created if needed)")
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
    from ..export.piece import export

    m = export(args.result, args.case, args.pose, args.piece, args.to, model=args.model, arch=args.arch,
               captures=args.captures, dtype="float64" if args.float64 else "float32",
               trust_edited=args.trust_edited)
    for f in m["files"].values():
        print(f"wrote {f['path']}")
    print(f"piece s in [{m['piece']['a']!r}, {m['piece']['b']!r}]: {m['property']['lo']!r} <= Y <= "
          f"{m['property']['hi']!r} (sensopt's bound on f widened by {m['widening']:.3g} for {m['dtype']}); "
          f"a verifier answering unsat on the .vnnlib re-proves it")
    return 0
