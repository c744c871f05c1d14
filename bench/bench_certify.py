"""Benchmark: the 16-piece certificate against plain inference, side by side in one run.

For each real checkpoint (../shared/peer-checkpoints, skipped when absent) and each
synthetic condition, on deterministic synthetic pose-paired crops:

* wall time of the bounds of a P-pose, 16-piece case (``crown`` and ``forward``);
* wall time of plain batched float64 inference over the same piece endpoints
  (P x 17 images), and the ratio;
* tightness: per piece, certified width (hi - lo) over the range of densely sampled
  outputs in that piece (median and worst);
* the 60-pose ``crown`` case on each network (the issue's target: under 20 s on 2 cores).

Usage: python bench/bench_certify.py [--poses 133] [--dense 33] [--shared ../shared]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.family import make_family
from sensopt.network import load_network
from sensopt.study.synthetic import SyntheticSpec, render, route_scenes
from sensopt.certification.witness import evaluate

NETS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]


def timed(fn, repeat=1):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=133)
    ap.add_argument("--dense", type=int, default=33, help="samples per piece for tightness")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    folder = Path(args.shared) / "peer-checkpoints"
    if not folder.exists():
        print(f"no checkpoints at {folder}: nothing to measure")
        return
    spec = SyntheticSpec(poses=args.poses)
    scene = route_scenes(args.poses, np.random.default_rng(7))
    clear = render(scene, spec, "clear")
    conds = {c: render(scene, spec, c) for c in ("fog", "night", "low_sun")}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, P = {args.poses}, 16 pieces, float64")
    print("crown, fwd: bounds of one P-pose 16-piece case; infer64: float64 inference of the original "
          "network at the P x 17 piece ends; infer32: float32 (oneDNN) inference of the simplified one")
    print(f"{'network':18s} {'cond':8s} {'crown s':>8s} {'fwd s':>7s} {'infer64':>8s} {'infer32':>8s} "
          f"{'crown/inf64':>11s} {'crown/inf32':>11s} {'width/sampled med':>17s} {'worst':>8s}")
    for fname, arch in NETS:
        net = load_network(folder / fname, arch)
        prep = PreparedNetwork.of(net)
        for cname, cond in conds.items():
            fam = make_family(clear, cond, cname)
            t_crown, pb = timed(lambda: bound_family(net, fam, 16, "crown", prepared=prep), args.repeat)
            t_fwd, _ = timed(lambda: bound_family(net, fam, 16, "forward", prepared=prep), args.repeat)
            ends = np.tile(np.linspace(0, 1, 17), (fam.P, 1))
            t_inf, _ = timed(lambda: evaluate(net.forward, fam, ends), args.repeat)
            t_inf32, _ = timed(lambda: evaluate(lambda x: prep.search.forward(x.float()), fam, ends),
                               args.repeat)
            # tightness against dense samples inside each piece
            s = np.concatenate([np.linspace(i / 16, (i + 1) / 16, args.dense) for i in range(16)])
            f = evaluate(prep.compiled.forward, fam, np.tile(s, (fam.P, 1))).reshape(fam.P, 16, args.dense)
            sampled = f.max(axis=2) - f.min(axis=2)
            width = pb.hi - pb.lo
            ratio = width / np.maximum(sampled, 1e-12)
            print(f"{arch:18s} {cname:8s} {t_crown:8.2f} {t_fwd:7.2f} {t_inf:8.2f} {t_inf32:8.2f} "
                  f"{t_crown / t_inf:11.2f} {t_crown / t_inf32:11.2f} {np.median(ratio):17.3f} "
                  f"{ratio.max():8.2f}")
        fam60 = make_family(clear[:60], conds["fog"][:60], "fog")
        t60, _ = timed(lambda: bound_family(net, fam60, 16, "crown", prepared=prep), args.repeat)
        print(f"{arch:18s} 60-pose 16-piece crown case (fog): {t60:.2f} s "
              f"({net.relu_count()} ReLUs, {prep.removed_units} dead units removed)")
    # oneDNN convolution path (float32) against the plain one, as the checkpoint README warns
    net32 = load_network(folder / NETS[1][0], NETS[1][1]).to(dtype=torch.float32)
    x = torch.as_tensor(clear[: min(args.poses, 133)].repeat(6, axis=0), dtype=torch.float32)
    with torch.no_grad():
        t_on, _ = timed(lambda: net32.forward(x), args.repeat)
        with torch.backends.mkldnn.flags(enabled=False):
            t_off, _ = timed(lambda: net32.forward(x), args.repeat)
    print(f"float32 inference of {len(x)} images on s_mixed: oneDNN on {t_on:.3f} s, off {t_off:.3f} s "
          f"(ratio {t_on / t_off:.1f})")


if __name__ == "__main__":
    main()
