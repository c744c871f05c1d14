"""Benchmark: the four bound methods side by side in one run, on the real students.

For each real checkpoint (../shared/peer-checkpoints, skipped when absent), on the
reference captures (../shared/reference, 4 poses clear -> fog, when present) and on
deterministic synthetic pose-paired crops (as bench_certify.py draws them; fog, night and
low sun), 16 equal pieces per pose:

* wall time of ``forward``, ``fast``, ``crown`` and ``alpha`` (best of ``--repeat``,
  interleaved), and their ratios;
* how often ``fast`` and ``crown`` tighten ``forward``, ``crown`` tightens ``fast`` and
  ``alpha`` tightens ``crown``: the fraction of
  pieces whose width hi - lo is smaller by more than 1e-12, and the median (over those
  pieces) and maximum width saved, in units of the output and as a fraction of the
  looser width;
* that no method is looser than the one it refines (fast and crown: forward; alpha: crown;
  counted, it must be 0). ``--study arterial`` measures a shipped world study's students
  on its own captures instead (the 168x56 students, where crown's cost shows).

Usage: python bench/bench_bounds_methods.py [--poses 32] [--repeat 2] [--shared ../shared]
       [--study arterial]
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

NETS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]
METHODS = ("forward", "fast", "crown", "alpha")
PAIRS = (("forward", "fast"), ("forward", "crown"), ("fast", "crown"), ("crown", "alpha"))
REFINES = (("forward", "fast"), ("forward", "crown"), ("crown", "alpha"))
STRICT = 1e-12


def timed(runs: dict, repeat: int):
    """Best wall time and last result of every run, the runs interleaved repeat by repeat
    (so a busy spell on a shared machine does not land on one method only)."""
    best = {name: float("inf") for name in runs}
    out = {}
    for _ in range(repeat):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            out[name] = fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best, out


def tightening(loose, tight):
    """(fraction strictly tighter, median and max width saved, median and max relative,
    pieces looser) of ``tight`` against ``loose``."""
    w0, w1 = loose.hi - loose.lo, tight.hi - tight.lo
    saved = w0 - w1
    rel = saved / np.maximum(w0, 1e-300)
    hit = saved > STRICT
    looser = int(((tight.lo < loose.lo) | (tight.hi > loose.hi)).sum())
    if not hit.any():
        return 0.0, 0.0, 0.0, 0.0, 0.0, looser
    return (float(hit.mean()), float(np.median(saved[hit])), float(saved.max()),
            float(np.median(rel[hit])), float(rel.max()), looser)


def cases(args):
    """(label, clear, cond) for every data set."""
    ref = Path(args.shared) / "reference" / "captures_S_clear_fog_4poses.npz"
    if ref.exists():
        z = np.load(ref)
        yield "capt fog", z["clear"].astype(np.float64), z["fog"].astype(np.float64)
    spec = SyntheticSpec(poses=args.poses)
    scene = route_scenes(args.poses, np.random.default_rng(7))
    clear = render(scene, spec, "clear")
    for cond in ("fog", "night", "low_sun"):
        yield f"syn {cond}", clear, render(scene, spec, cond)


def study_nets(name, poses):
    """(arch, network, [(label, clear, cond)]) of a shipped world study's students."""
    from sensopt.study.studies import build_study, load_study

    built = build_study(load_study(name))
    caps = built.captures()
    take = np.linspace(0, caps.P - 1, min(poses, caps.P)).round().astype(int)
    data = [(f"{name[:4]} {c}", *(a[take] for a in caps.segment(c))) for c in caps.condition_names]
    for student, _, arch in built.students:
        yield arch, built.network(student), data


def peer_nets(args, folder):
    for fname, arch in NETS:
        if not (folder / fname).exists():
            print(f"{fname} absent: skipped")
            continue
        yield arch, load_network(folder / fname, arch), list(cases(args))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=32, help="synthetic poses per condition")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--study", help="a shipped world study (e.g. arterial): its students on its captures")
    args = ap.parse_args()
    folder = Path(args.shared) / "peer-checkpoints"
    if not args.study and not folder.exists():
        print(f"no checkpoints at {folder}: nothing to measure")
        return
    torch.backends.mkldnn.enabled = False  # ~10x faster on these students (their README)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, 16 pieces, float64, "
          f"best of {args.repeat}; 'tighter': fraction of pieces narrower by > {STRICT:g}, "
          "then median (over those) / max width saved in output units and relative")
    head = (f"{'network':14s} {'data':11s} {'P':>3s} " + " ".join(f"{m + ' s':>8s}" for m in METHODS)
            + f" {'fa/fwd':>6s} {'fa/cr':>6s} {'cr/fwd':>6s} {'al/cr':>6s}"
            + "".join(f" | {t + ' vs ' + lo:^40s}" for lo, t in PAIRS))
    print(head)
    print(" " * (31 + 9 * len(METHODS) + 28) + "".join(
        f" | {'tighter':>7s} {'med':>8s} {'max':>8s} {'med rel':>7s} {'max rel':>7s}" for _ in PAIRS))
    looser = 0
    nets = study_nets(args.study, args.poses) if args.study else peer_nets(args, folder)
    for arch, net, data in nets:
        prep = PreparedNetwork.of(net)
        for label, clear, cond in data:
            fam = make_family(clear, cond, label)
            t, pb = timed({m: (lambda m=m: bound_family(net, fam, 16, m, prepared=prep))
                           for m in METHODS}, args.repeat)
            row = (f"{arch:14s} {label:11s} {fam.P:3d} " + " ".join(f"{t[m]:8.2f}" for m in METHODS)
                   + f" {t['fast'] / t['forward']:6.2f} {t['fast'] / t['crown']:6.2f}"
                   f" {t['crown'] / t['forward']:6.2f} {t['alpha'] / t['crown']:6.2f}")
            for loose, tight in PAIRS:
                frac, med, mx, mrel, xrel, bad = tightening(pb[loose], pb[tight])
                if (loose, tight) in REFINES:
                    looser += bad
                row += f" | {frac:7.2f} {med:8.2e} {mx:8.2e} {mrel:7.3f} {xrel:7.3f}"
            print(row, flush=True)
    print(f"pieces where a method is looser than the one it refines: {looser}")


if __name__ == "__main__":
    main()
