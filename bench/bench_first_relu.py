"""Benchmark: the sparse first ReLU and the sized batch against the dense pass, side by side.

For every student of a shipped world study (default: the arterial, 168x56 students), on
its own captures (the first ``--poses`` poses of one condition, 16 equal pieces each),
times ``forward`` and ``fast`` four ways, interleaved repeat by repeat:

* dense, batch 512 (the engine before ``bounds/first_relu.py``);
* dense, batch sized to the network (``piecewise.auto_batch``);
* sparse first ReLU, batch 512;
* sparse first ReLU, sized batch (what sensopt runs);

and prints ms per piece, the speed-up of each against the first, and the largest
difference of the bounds from the dense ones (rounding only; it must be ~1e-16).

Usage: python bench/bench_first_relu.py [--study arterial] [--condition low_sun]
       [--poses 16] [--repeat 2]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import sensopt.bounds.crown as crown
from sensopt.bounds.piecewise import SegmentBounder, auto_batch
from sensopt.family import make_family
from sensopt.study.studies import build_study, load_study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="arterial")
    ap.add_argument("--condition", default="low_sun")
    ap.add_argument("--poses", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    built = build_study(load_study(args.study))
    caps = built.captures()
    clear, cond = caps.segment(args.condition)
    P = min(args.poses, caps.P)
    family = make_family(clear[:P], cond[:P], args.condition)
    edges = np.linspace(0.0, 1.0, 17)
    pose = np.repeat(np.arange(P), 16)
    a, b = np.tile(edges[:-1], P), np.tile(edges[1:], P)
    sparse_operator = crown.sparse_operator
    for name, _, _ in built.students:
        net = built.network(name)
        for method in ("forward", "fast"):
            sized = auto_batch(SegmentBounder(net, family, method, batch=1).prep.compiled)
            runs = {("dense", 512): None, ("dense", sized): None,
                    ("sparse", 512): None, ("sparse", sized): None}
            best = {k: np.inf for k in runs}
            for _ in range(args.repeat):
                for mode, batch in runs:
                    crown.sparse_operator = sparse_operator if mode == "sparse" else (lambda block: None)
                    try:
                        sb = SegmentBounder(net, family, method, batch=batch)
                        t0 = time.perf_counter()
                        runs[(mode, batch)] = sb.bound(pose, a, b)
                        best[(mode, batch)] = min(best[(mode, batch)], time.perf_counter() - t0)
                    finally:
                        crown.sparse_operator = sparse_operator
            ref = runs[("dense", 512)]
            base = best[("dense", 512)]
            print(f"{name} {method} ({P} poses x 16 pieces, {args.condition}):")
            for (mode, batch), out in runs.items():
                diff = max(float(np.abs(out[k] - ref[k]).max()) for k in ("lo", "hi"))
                ms = 1000 * best[(mode, batch)] / pose.size
                print(f"  {mode:6s} batch {batch:3d}: {ms:7.2f} ms/piece  "
                      f"{base / best[(mode, batch)]:5.2f}x  max |bound - dense| {diff:.1e}")


if __name__ == "__main__":
    main()
