"""The exported graph's float widening against sensopt's bound's width (issue 24, item 2).

For the two peer students (../shared/peer-checkpoints, skipped when absent) and a
PilotNet-style network sized to their 3x28x84 input (tests/helpers.py ``pilotnet``: random
weights, fixed seed; He-normal and torch's default uniform initialisation), on the highway
study's fog captures, 16 pieces a pose: for each (pose, piece) the width of sensopt's CROWN
bound on f, the float32 widening E32 and the float64 one E64 (sensopt/export/floaterror.py),
and their ratios to the width. A ratio above 0.1 is what export warns about.

    python bench/bench_widening.py [--poses 3,70 | --poses 0:144:8] [--pieces 0,7,15 | --pieces all]
                                   [--networks students]

ends with a summary per network: how many pieces are within 10%, and the largest ratio.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from helpers import pilotnet  # noqa: E402

from sensopt.captures import read_captures  # noqa: E402
from sensopt.export.floaterror import evaluation_error  # noqa: E402
from sensopt.export.piece import bound_piece, clamp_ends  # noqa: E402
from sensopt.network import load_network  # noqa: E402

PEERS = ROOT.parent / "shared" / "peer-checkpoints"


def _ints(text: str, n: int) -> list:
    if text == "all":
        return list(range(n))
    if ":" in text:
        return list(range(n))[slice(*(int(v) if v else None for v in text.split(":")))]
    return [int(v) for v in text.split(",")]


def networks(which: str = "all"):
    for fname, arch, name in (("S_clear_84x28.pth", "s_clear_84x28", "S_clear_84x28"),
                              ("S_mixed_84x28_w3.pth", "s_mixed_84x28", "S_mixed_84x28")):
        if (PEERS / fname).exists():
            yield name, load_network(PEERS / fname, arch)
        else:
            print(f"# {name}: {PEERS / fname} absent, skipped")
    if which == "students":
        return
    yield "PilotNet (He init)", pilotnet(he=True)
    yield "PilotNet (torch init)", pilotnet(he=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", default="3,70")
    ap.add_argument("--pieces", default="0,7,15")
    ap.add_argument("--condition", default="fog")
    ap.add_argument("--networks", choices=("all", "students"), default="all")
    args = ap.parse_args(argv)
    caps = read_captures(ROOT / "studies" / "highway" / "captures.npz")
    n = 16
    poses = _ints(args.poses, caps.clear.shape[0])
    pieces = _ints(args.pieces, n)
    summary = {}
    print(f"{'network':22s} {'pose':>4s} {'piece':>5s} {'width':>10s} {'E32':>10s} {'E32/width':>10s} "
          f"{'E64':>10s} {'E64/width':>10s} {'s':>5s}")
    for name, net in networks(args.networks):
        for pose in poses:
            clear, cond = caps.clear[pose], caps.conditions[args.condition][pose]
            for j in pieces:
                t0 = time.perf_counter()
                a, b = j / n, (j + 1) / n
                bd = bound_piece(net, clear, cond, a, b, "crown")
                width = bd["hi"] - bd["lo"]
                e = {dt: evaluation_error(net, clear, cond - clear, *clamp_ends(a, b, dt), dt)
                     for dt in ("float32", "float64")}
                print(f"{name:22s} {pose:4d} {j:5d} {width:10.3g} {e['float32']:10.3g} {e['float32'] / width:10.3g} "
                      f"{e['float64']:10.3g} {e['float64'] / width:10.3g} {time.perf_counter() - t0:5.1f}", flush=True)
                summary.setdefault(name, []).append((e["float32"] / width, e["float64"] / width, pose, j))
    for name, rows in summary.items():
        r32 = max(rows)
        print(f"# {name}: float32 within 10% on {sum(r[0] <= 0.1 for r in rows)} of {len(rows)} pieces "
              f"(largest {r32[0]:.3g} at pose {r32[2]} piece {r32[3]}); float64 on "
              f"{sum(r[1] <= 0.1 for r in rows)} (largest {max(r[1] for r in rows):.3g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
