"""The exported graph's float widening against sensopt's bound's width (issue 24, item 2).

For the two peer students (../shared/peer-checkpoints, skipped when absent) and a
PilotNet-style network sized to their 3x28x84 input (tests/helpers.py ``pilotnet``: random
weights, fixed seed; He-normal and torch's default uniform initialisation), on the highway
study's fog captures, 16 pieces a pose: for each (pose, piece) the width of sensopt's CROWN
bound on f, the float32 widening E32 and the float64 one E64 (sensopt/export/floaterror.py),
and their ratios to the width. A ratio above 0.1 is what export warns about.

    python bench/bench_widening.py [--poses 3,70] [--pieces 0,7,15]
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


def networks():
    for fname, arch, name in (("S_clear_84x28.pth", "s_clear_84x28", "S_clear_84x28"),
                              ("S_mixed_84x28_w3.pth", "s_mixed_84x28", "S_mixed_84x28")):
        if (PEERS / fname).exists():
            yield name, load_network(PEERS / fname, arch)
        else:
            print(f"# {name}: {PEERS / fname} absent, skipped")
    yield "PilotNet (He init)", pilotnet(he=True)
    yield "PilotNet (torch init)", pilotnet(he=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", default="3,70")
    ap.add_argument("--pieces", default="0,7,15")
    ap.add_argument("--condition", default="fog")
    args = ap.parse_args(argv)
    caps = read_captures(ROOT / "studies" / "highway" / "captures.npz")
    poses = [int(p) for p in args.poses.split(",")]
    pieces = [int(p) for p in args.pieces.split(",")]
    n = 16
    print(f"{'network':22s} {'pose':>4s} {'piece':>5s} {'width':>10s} {'E32':>10s} {'E32/width':>10s} "
          f"{'E64':>10s} {'E64/width':>10s} {'s':>5s}")
    for name, net in networks():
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
