"""Benchmark: the arterial-size students (the seed paper's Table 2) at 133 poses, side by side.

For each student of the shipped arterial study (168x56 input; clear-trained 50,944 ReLUs,
mixed-trained 101,888), on deterministic synthetic 168x56 pose-paired crops (P = 133), one
condition at a time:

* infer32: one float32 forward pass over the P x 17 piece ends (the floor: what evaluating
  the network where the certificate's pieces meet costs);
* t16: the seed paper's 16-piece certificate: bounds on 16 uniform pieces of every pose,
  then the exact programme for square and triangle, both signs (target: under 30 s);
* texact: the exact criterion, branch and bound until certified minus exhibited is below
  0.1% of tol for circle, square and triangle (``certify_case``, gap 1e-3 tol; target:
  under 2 minutes), the pieces it ended with and the largest gap left (in tol);
* the ratios t16 / infer32 and texact / infer32;
* when auto_LiRPA is importable: its CROWN on ``--lirpa-poses`` poses x 16 pieces against
  ours (``crown``) on the same pieces, both float64 (``sensopt.bounds.auto_lirpa``).

``--method`` is the bound method of t16 and texact (default: the arterial study's ``fast``).
``--device cuda`` runs the bounds on a GPU where one is lent; its bounds are compared with
the CPU's in the same run (largest difference against the margin).

``--world`` takes the arterial study's own captures (its route, 132 poses) instead.

Usage: python bench/bench_arterial.py [--poses 133] [--conditions fog] [--method fast] [--world]
       [--students clear-trained,mixed-trained] [--lirpa-poses 2] [--device cpu|cuda]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from sensopt.network.architecture import parse_arch
from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.certification.branch import Budget
from sensopt.captures import read_captures
from sensopt.certification.options import CertifyOptions
from sensopt.certification.run import certify_case
from sensopt.certification.spec import CaseSpec
from sensopt.family import make_family
from sensopt.network import load_network
from sensopt.study.synthetic import SyntheticSpec, render, route_scenes
from sensopt.vehicle.inputs import linear_tolerance
from sensopt.certification.witness import evaluate

from bench_branch import seed_certificate  # the seed paper's method, as bench_branch times it

STUDY = Path(__file__).resolve().parents[1] / "studies" / "arterial"
STUDENTS = {"clear-trained": "s_clear_168x56", "mixed-trained": "s_mixed_168x56"}


def _seconds(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def certificate16(net, fam, method, prep):
    """(bounds, worst signed value per class) of the seed paper's 16-piece certificate."""
    _, _, out, pb = seed_certificate(net, fam, method, prep, with_bounds=True)
    return pb, {k: hi if abs(hi) >= abs(lo) else lo for k, (lo, hi) in out.items()}


def lirpa_rows(net, fam, poses, prep):
    from sensopt.bounds import auto_lirpa, piecewise

    if auto_lirpa.version() is None or poses < 1:
        return None
    few = list(range(min(poses, fam.P)))
    t_ours, ours = piecewise.time_crown(net, fam, 16, few, method="crown", prepared=prep)
    t_lirpa, theirs = piecewise.time_crown(net, fam, 16, few, prepared=prep)
    looser = float(np.max(np.maximum(ours.hi - theirs.hi, theirs.lo - ours.lo)))
    return t_ours, t_lirpa, looser


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=133)
    ap.add_argument("--conditions", default="fog")
    ap.add_argument("--method", default="fast")
    ap.add_argument("--students", default=",".join(STUDENTS))
    ap.add_argument("--lirpa-poses", type=int, default=2)
    ap.add_argument("--no-exact", action="store_true", help="skip the branch and bound column")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--world", action="store_true",
                    help="the arterial study's own captures (its route, 132 poses) instead of synthetic crops")
    args = ap.parse_args()
    tol = linear_tolerance()
    if args.world:
        caps = read_captures(STUDY / "captures.npz")
        clear = np.asarray(caps.clear)[: args.poses]
        frames = lambda c: np.asarray(caps.conditions[c])[: args.poses]  # noqa: E731
    else:
        spec = SyntheticSpec(poses=args.poses, size=(168, 56))
        scene = route_scenes(args.poses, np.random.default_rng(7))
        clear = render(scene, spec, "clear")
        frames = lambda c: render(scene, spec, c)  # noqa: E731
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, P = {len(clear)} "
          f"({'the study captures' if args.world else 'synthetic crops'}), "
          f"method {args.method}, device {args.device}, tol = {tol:.6f}, float64 bounds")
    rows = []
    for name in [s.strip() for s in args.students.split(",") if s.strip()]:
        arch = parse_arch(STUDENTS[name])
        net = load_network(STUDY / f"{name}.pt", arch)
        cpu_net, cpu_prep = net, PreparedNetwork.of(net)
        net, prep = cpu_net, cpu_prep
        if args.device != "cpu":
            net = cpu_net.to(device=args.device)
            prep = PreparedNetwork.of(net)
        warm = make_family(clear[:2], clear[1::-1].copy(), "warm-up")
        bound_family(net, warm, 2, args.method, prepared=prep)  # one-time costs, not timed
        for cname in [c.strip() for c in args.conditions.split(",") if c.strip()]:
            fam = make_family(clear, frames(cname), cname)
            ends = np.tile(np.linspace(0, 1, 17), (fam.P, 1))
            net32 = prep.search
            t_inf, _ = _seconds(lambda: evaluate(lambda x: net32.forward(x.float()), fam, ends))
            t16, (pb, worst) = _seconds(lambda: certificate16(net, fam, args.method, prep))
            row = {"student": name, "relus": net.relu_count(), "cond": cname, "infer32": t_inf,
                   "t16": t16, "worst16": {k: v / tol for k, v in worst.items()}}
            if not args.no_exact:
                spec = CaseSpec.of(CertifyOptions(pieces=16, method=args.method, profiles="circle,square,triangle"),
                                   fam.P, tol=tol, window=None, budget=Budget(gap=1e-3 * tol, time_limit=600))
                t_ex, case = _seconds(lambda: certify_case(net, fam, spec, prepared=prep))
                row.update(texact=t_ex, pieces=case.pieces.N,
                           gaps={k: o.gap / tol for k, o in case.outcomes.items()},
                           verdict=case.verdict)
            if args.device == "cpu":
                row["lirpa"] = lirpa_rows(net, fam, args.lirpa_poses, prep)
            else:  # the same pieces on the CPU: the difference against the margin
                t_cpu, (ref, _) = _seconds(lambda: certificate16(cpu_net, fam, args.method, cpu_prep))
                diff = float(np.max(np.maximum(np.abs(pb.lo - ref.lo), np.abs(pb.hi - ref.hi))))
                row.update(t16_cpu=t_cpu, cpu_diff=diff, margin=float(np.max(ref.margin)))
            rows.append(row)
            print(f"[{name} {cname}] " + ", ".join(
                f"{k} {v:.2f}" for k, v in row.items() if isinstance(v, float)), flush=True)
    print()
    print(f"{'student':14s} {'ReLUs':>7s} {'cond':8s} {'infer32 s':>9s} {'t16 s':>7s} {'t16/inf':>8s} "
          f"{'texact s':>8s} {'tex/inf':>8s} {'pieces':>7s} {'gap/tol':>8s} {'verdict':>12s}")
    for r in rows:
        ex = (f"{r['texact']:8.2f} {r['texact'] / r['infer32']:8.0f} {r['pieces']:7d} "
              f"{max(r['gaps'].values()):8.5f} {r['verdict']:>12s}"
              if "texact" in r else "")
        print(f"{r['student']:14s} {r['relus']:7d} {r['cond']:8s} {r['infer32']:9.3f} {r['t16']:7.2f} "
              f"{r['t16'] / r['infer32']:8.0f} {ex}")
    for r in rows:
        if "cpu_diff" in r:
            print(f"{r['student']:14s} {r['cond']:8s} {args.device} against cpu: t16 {r['t16']:.2f} s "
                  f"against {r['t16_cpu']:.2f} s; bounds differ by at most {r['cpu_diff']:.2e} "
                  f"(margin {r['margin']:.2e})")
    lirpa = [r for r in rows if r.get("lirpa")]
    if lirpa:
        print()
        print(f"auto_LiRPA CROWN against ours (crown), {args.lirpa_poses} poses x 16 pieces, float64:")
        for r in lirpa:
            t_ours, t_lirpa, looser = r["lirpa"]
            print(f"  {r['student']:14s} {r['cond']:8s} ours {t_ours:6.2f} s, auto_LiRPA {t_lirpa:6.2f} s "
                  f"(ratio {t_lirpa / t_ours:.1f}); ours looser by at most {looser:.2e}")
    else:
        print("no auto_LiRPA column (auto_LiRPA does not import, or --lirpa-poses 0)")


if __name__ == "__main__":
    main()
