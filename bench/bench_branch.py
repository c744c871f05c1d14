"""Benchmark: adaptive branch and bound against the seed paper's 16-piece certificate, and
the MILP back end against the exact programme, side by side in one run.

For each real checkpoint (../shared/peer-checkpoints, skipped when absent) and each
synthetic condition, on deterministic synthetic pose-paired crops (P poses):

* t16: wall time of the seed paper's method: bounds of a P-pose, 16-piece case
  (``bound_family`` with a fresh ``SegmentBounder``), then the exact programme (``dp``) on
  those pieces for square and triangle, both signs; its certified worst value (the signed
  extreme of larger magnitude) in units of tol;
* tbb: wall time of ``certify_case`` with circle, square, triangle and a budget of
  gap = 1e-3 tol (time limit 600 s): branch and bound until certified minus exhibited is
  below 0.1% tol for each class; tbb/t16 (goal: at most 3x), the gap reached per class in
  units of tol, final pieces, statuses (lo side, hi side), ``case.timings``, and where the
  refinement's time goes (bounding split pieces, the criterion's programme, float64
  replays; measured by wrapping those calls, the library is untouched);
* MILP: on the final refined pieces of the case (sign +1, the largest road average), for
  rate:0.02, rate:0.1, rate:0.3, segments:3 and monotone, the time and value of HiGHS
  (time limit 120 s per MILP; monotone solves onset and clearing, so up to 2 x 120 s)
  against the exact dynamic programme; a HiGHS value is its padded MIP dual bound, sound
  even when the time limit ends the solve.

Timings are wall clock (time.perf_counter), one run each, torch's default thread count.
Values are road-averaged steering deviations in units of tol.

Usage: python bench/bench_branch.py [--poses 133] [--shared ../shared]
       [--conditions fog,night,low_sun] [--nets s_clear_84x28,s_mixed_84x28]
       [--milp-limit 120] [--no-milp]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sensopt.bounds import PieceSet, SegmentBounder, bound_family
from sensopt.certification.branch import Budget
from sensopt.certification.options import CertifyOptions
from sensopt.certification.run import certify_case
from sensopt.certification.spec import CaseSpec
from sensopt.criterion.profile import maximise, parse_profile
from sensopt.family import make_family
from sensopt.network import load_network
from sensopt.study.synthetic import SyntheticSpec, render, route_scenes
from sensopt.core.timing import stage_times
from sensopt.vehicle.inputs import linear_tolerance

NETS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]
CONDITIONS = ("fog", "night", "low_sun")
MILP_CLASSES = ("rate:0.02", "rate:0.1", "rate:0.3", "segments:3", "monotone")


def worst(lo: float, hi: float) -> float:
    return hi if abs(hi) >= abs(lo) else lo


def seed_certificate(net, fam, method="crown", prepared=None, with_bounds=False):
    """The seed paper's method: 16 uniform pieces, exact programme for square, triangle.
    (seconds, seconds of the bounds, {class: (lo, hi)}), and the bounds if asked."""
    t0 = time.perf_counter()
    pb = bound_family(net, fam, 16, method, prepared=prepared,
                      bounder=SegmentBounder(net, fam, method=method, prepared=prepared))
    t_bounds = time.perf_counter() - t0
    ps = PieceSet.from_bounds(pb)
    out = {}
    for name in ("square", "triangle"):
        cls = parse_profile(name)
        hi = maximise(ps.upper(1.0), cls, "dp").value
        lo = -maximise(ps.upper(-1.0), cls, "dp").value
        out[name] = (lo, hi)
    seconds = time.perf_counter() - t0
    return (seconds, t_bounds, out, pb) if with_bounds else (seconds, t_bounds, out)


def milp_rows(case, tol, limit, log):
    g = case.pieces.upper(1.0)
    rows = []
    for spec in MILP_CLASSES:
        cls = parse_profile(spec)
        t0 = time.perf_counter()
        m_dp = maximise(g, cls, "dp")
        t_dp = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            m_h = maximise(g, cls, "highs", time_limit=limit)
            err = None
        except Exception as exc:  # report, do not fix: the library is being edited
            m_h, err = None, f"{type(exc).__name__}: {exc}"
        t_h = time.perf_counter() - t0
        row = {"cls": spec, "t_dp": t_dp, "v_dp": m_dp.value / tol, "dp_info": dict(m_dp.info),
               "t_h": t_h, "err": err}
        if m_h is not None:
            info = m_h.info
            row.update(v_h=m_h.value / tol, status=m_h.status, info=dict(info),
                       hit_limit=(m_h.status == "time_limit" or t_h >= limit * 0.98),
                       sound=m_h.value >= m_dp.value - float(info.get("pad", 0.0)) / g.P - 1e-9)
        rows.append(row)
        log(f"    milp {spec:10s} dp {t_dp:7.3f} s  highs {t_h:7.2f} s  "
            f"{'' if err is None else 'ERROR ' + err}")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=133)
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--conditions", default=",".join(CONDITIONS),
                    help="comma-separated subset of fog,night,low_sun")
    ap.add_argument("--nets", default=",".join(a for _, a in NETS),
                    help="comma-separated subset of the architectures (or file names)")
    ap.add_argument("--milp-limit", type=float, default=120.0, help="HiGHS time limit per MILP (s)")
    ap.add_argument("--no-milp", action="store_true", help="skip the MILP comparison")
    args = ap.parse_args()
    folder = Path(args.shared) / "peer-checkpoints"
    if not folder.exists():
        print(f"no checkpoints at {folder}: nothing to measure")
        return
    wanted_nets = {s.strip() for s in args.nets.split(",") if s.strip()}
    nets = [(f, a) for f, a in NETS if a in wanted_nets or f in wanted_nets or Path(f).stem in wanted_nets]
    nets = [(f, a) for f, a in nets if (folder / f).exists()]
    if not nets:
        print(f"none of {sorted(wanted_nets)} found in {folder}: nothing to measure")
        return
    cond_names = [c.strip() for c in args.conditions.split(",") if c.strip()]
    bad = [c for c in cond_names if c not in CONDITIONS]
    if bad:
        ap.error(f"unknown condition(s) {bad}; choose from {', '.join(CONDITIONS)}")

    tol = linear_tolerance()
    gap = 1e-3 * tol
    spec = SyntheticSpec(poses=args.poses)
    scene = route_scenes(args.poses, np.random.default_rng(7))
    clear = render(scene, spec, "clear")
    conds = {c: render(scene, spec, c) for c in cond_names}
    profiles = [parse_profile("circle"), parse_profile("square"), parse_profile("triangle")]

    print(__doc__)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, P = {args.poses}, "
          f"tol = {tol:.6f}, gap = 1e-3 tol = {gap:.3g}, float64")
    print()

    def log(msg):
        print(msg, flush=True)

    results = []
    for fname, arch in nets:
        net = load_network(folder / fname, arch)
        # warm-up (not timed): torch's one-time costs would otherwise land on the first t16
        few = make_family(clear[:2], next(iter(conds.values()))[:2], "warm-up")
        bound_family(net, few, 2, bounder=SegmentBounder(net, few))
        for cname, cond in conds.items():
            fam = make_family(clear, cond, cname)
            t16, t16_bounds, seed = seed_certificate(net, fam)
            log(f"[{arch} {cname}] t16 = {t16:.2f} s (bounds {t16_bounds:.2f} s)")
            t0 = time.perf_counter()
            try:
                with stage_times() as st:
                    spec = CaseSpec.of(CertifyOptions(pieces=16, profiles=[c.name for c in profiles]), fam.P,
                                       tol=tol, window=None, budget=Budget(gap=gap, time_limit=600))
                    case = certify_case(net, fam, spec)
                err = None
            except Exception:
                import traceback

                case, err = None, traceback.format_exc()
            tbb = time.perf_counter() - t0
            meters = {"criterion": (st.seconds["criterion"], st.calls["criterion"]),
                      "replay_refine": st.since("refine", "replay")}
            split = {"seconds": st.seconds["split"], "calls": st.calls["split"],
                     "pieces": st.counts["split_pieces"]}
            r = {"arch": arch, "cond": cname, "t16": t16, "t16_bounds": t16_bounds,
                 "seed": seed, "tbb": tbb, "err": err, "meters": meters, "split": split}
            if err is not None:
                log(f"[{arch} {cname}] certify_case raised after {tbb:.1f} s:\n{err}")
                results.append(r)
                continue
            r["case"] = case
            r["load"] = os.getloadavg()[0]
            log(f"[{arch} {cname}] tbb = {tbb:.2f} s, {tbb / t16:.2f}x, pieces {case.pieces.N}, "
                f"load average {r['load']:.2f}")
            if not args.no_milp:
                r["milp"] = milp_rows(case, tol, args.milp_limit, log)
            results.append(r)

    print()
    print("== 1. seed paper's 16-piece certificate against branch and bound (values in tol) ==")
    print(f"{'network':14s} {'cond':8s} {'t16 s':>7s} {'(bnds)':>7s} {'tbb s':>8s} {'tbb/t16':>8s} "
          f"{'sq16':>8s} {'sqBB':>8s} {'sqExh':>8s} {'tri16':>8s} {'triBB':>8s} {'triExh':>8s} "
          f"{'pieces':>7s} {'verdict':>10s} {'load':>5s}")
    for r in results:
        sq16, tri16 = worst(*r["seed"]["square"]), worst(*r["seed"]["triangle"])
        if r["err"]:
            print(f"{r['arch']:14s} {r['cond']:8s} {r['t16']:7.2f} {r['t16_bounds']:7.2f} "
                  f"{r['tbb']:8.2f} {r['tbb'] / r['t16']:8.2f} {sq16 / tol:8.4f} {'':>8s} {'':>8s} "
                  f"{tri16 / tol:8.4f}   certify_case RAISED (traceback above)")
            continue
        c = r["case"]
        sq, tri = c.outcomes["square"], c.outcomes["triangle"]
        print(f"{r['arch']:14s} {r['cond']:8s} {r['t16']:7.2f} {r['t16_bounds']:7.2f} {r['tbb']:8.2f} "
              f"{r['tbb'] / r['t16']:8.2f} {sq16 / tol:8.4f} {sq.worst() / tol:8.4f} "
              f"{sq.worst('exh') / tol:8.4f} {tri16 / tol:8.4f} {tri.worst() / tol:8.4f} "
              f"{tri.worst('exh') / tol:8.4f} {c.pieces.N:7d} {c.verdict:>10s} {r['load']:5.2f}")
    print("  sq16/tri16: certified worst (signed extreme of larger magnitude) on 16 uniform pieces;"
          " sqBB/triBB: after branch and bound; Exh: exhibited (float64 replay).")
    print("  (bnds): the bound_family part of t16 (the rest is the four exact programmes)."
          f" load: 1-minute load average after tbb ({os.cpu_count()} CPUs; above that, other"
          " processes shared the cores and the timings are inflated).")

    print()
    print("== 2. branch and bound: gap reached (units of tol, goal <= 0.001), statuses (lo, hi), rounds ==")
    print(f"{'network':14s} {'cond':8s} {'gap circ':>9s} {'gap sq':>9s} {'gap tri':>9s} "
          f"{'status square':>22s} {'status triangle':>22s} {'rounds sq':>9s} {'rounds tri':>10s} "
          f"{'pcs/pose max':>12s}")
    for r in results:
        if r["err"]:
            continue
        c = r["case"]
        o = c.outcomes
        st = lambda k: "/".join(o[k].status)  # noqa: E731
        it = lambda k: "/".join(str(i) for i in o[k].iterations)  # noqa: E731
        print(f"{r['arch']:14s} {r['cond']:8s} {o['circle'].gap / tol:9.2e} {o['square'].gap / tol:9.2e} "
              f"{o['triangle'].gap / tol:9.2e} {st('square'):>22s} {st('triangle'):>22s} "
              f"{it('square'):>9s} {it('triangle'):>10s} {int(c.pieces.counts().max()):12d}")

    print()
    print("== 2b. where tbb goes (seconds; fractions of tbb in brackets) ==")
    print("  bounds: certify_case's 16-piece bounds; witness: witness search; refine: branch and bound"
          " + rechecks; bounder: all SegmentBounder time (initial + splits).")
    print("  split: PieceSet.split (bounding the children); crit: every maximise in the case"
          " (initial + rounds + rechecks, all inside refine); replay: float64 replays inside refine;"
          " other = refine - split - crit - replay; prep+misc = tbb - bounds - witness - refine"
          " (PreparedNetwork.of, result assembly).")
    print(f"{'network':14s} {'cond':8s} {'tbb':>7s} {'bounds':>7s} {'witness':>8s} {'refine':>7s} "
          f"{'bounder':>8s} {'split':>15s} {'crit':>15s} {'replay':>15s} {'other':>7s} "
          f"{'split pcs':>9s} {'prep+misc':>9s}")
    for r in results:
        if r["err"]:
            continue
        tm = r["case"].timings
        tbb = r["tbb"]
        cs, cn = r["meters"]["criterion"]
        rs, rn = r["meters"]["replay_refine"]
        ss, sn = r["split"]["seconds"], r["split"]["calls"]
        other = tm["refine_s"] - ss - cs - rs
        misc = tbb - tm["bounds_s"] - tm["witness_s"] - tm["refine_s"]
        f = lambda s, n: f"{s:6.2f}[{s / tbb:4.0%}]x{n}"  # noqa: E731
        print(f"{r['arch']:14s} {r['cond']:8s} {tbb:7.2f} {tm['bounds_s']:7.2f} {tm['witness_s']:8.2f} "
              f"{tm['refine_s']:7.2f} {tm['bounder_s']:8.2f} {f(ss, sn):>15s} {f(cs, cn):>15s} "
              f"{f(rs, rn):>15s} {other:7.2f} {r['split']['pieces']:9d} {misc:9.2f}")
        print(f"{'':23s} case.timings = " + ", ".join(f"{k}={v:.3f}" for k, v in tm.items()
                                                       if isinstance(v, (int, float))))
    print("  xN: number of calls; replays in the witness phase (s = 0, 1 and the search's four) are"
          " inside witness.")

    if not args.no_milp:
        print()
        print(f"== 3. MILP (HiGHS, limit {args.milp_limit:g} s per solve) against the exact programme"
              " (dp) on the final refined pieces, sign +1, values in tol ==")
        print(f"{'network':14s} {'cond':8s} {'class':10s} {'pieces':>6s} {'dp s':>8s} {'highs s':>8s} "
              f"{'highs/dp':>9s} {'v dp':>9s} {'v highs':>9s} {'(h-dp)/tol':>10s} {'status':>10s} "
              f"{'mip_gap':>9s} {'nodes':>7s} {'notes'}")
        for r in results:
            if r["err"]:
                continue
            N = r["case"].pieces.N
            for row in r["milp"]:
                if row["err"]:
                    print(f"{r['arch']:14s} {r['cond']:8s} {row['cls']:10s} {N:6d} {row['t_dp']:8.3f} "
                          f"{row['t_h']:8.2f} {'':>9s} {row['v_dp']:9.5f}  HiGHS RAISED: {row['err']}")
                    continue
                info = row["info"]
                notes = []
                if row["hit_limit"]:
                    notes.append("TIME LIMIT (value = dual bound)")
                if not row["sound"]:
                    notes.append("BELOW EXACT VALUE")
                if "direction" in info:
                    notes.append(f"dir={info['direction']}")
                if "dp" in row["dp_info"]:
                    notes.append("dp fell back to MILP")
                if "candidates" in row["dp_info"]:
                    notes.append(f"dp cand={row['dp_info']['candidates']}")
                notes.append(f"model_status={info.get('model_status', '?')}")
                if "incumbent" in info and info["incumbent"] is not None:
                    notes.append(f"incumbent={info['incumbent'] / r['case'].pieces.P / tol:.5f}")
                mg = info.get("mip_gap")
                nodes = info.get("mip_node_count")
                print(f"{r['arch']:14s} {r['cond']:8s} {row['cls']:10s} {N:6d} {row['t_dp']:8.3f} "
                      f"{row['t_h']:8.2f} {row['t_h'] / max(row['t_dp'], 1e-9):9.1f} {row['v_dp']:9.5f} "
                      f"{row['v_h']:9.5f} {row['v_h'] - row['v_dp']:10.2e} {row['status']:>10s} "
                      f"{(f'{mg:.2e}' if mg is not None else '-'):>9s} "
                      f"{(str(nodes) if nodes is not None else '-'):>7s} {'; '.join(notes)}")
        print("  monotone: onset and clearing are two MILPs, highs s is their total; info is the chosen"
              " direction's. incumbent: HiGHS's best feasible objective (mean, tol units).")

    print()
    problems = []
    for r in results:
        tag = f"{r['arch']} {r['cond']}"
        if r["err"]:
            problems.append(f"{tag}: certify_case raised")
            continue
        if r["tbb"] / r["t16"] > 3:
            problems.append(f"{tag}: tbb/t16 = {r['tbb'] / r['t16']:.2f} > 3")
        for k, o in r["case"].outcomes.items():
            if any(s != "converged" for s in o.status):
                problems.append(f"{tag}: {k} status {o.status}")
            if o.gap > gap * (1 + 1e-9):
                problems.append(f"{tag}: {k} gap {o.gap / tol:.2e} tol > 1e-3 tol")
        for row in r.get("milp", []):
            if row["err"]:
                problems.append(f"{tag}: HiGHS raised on {row['cls']}")
            elif row["hit_limit"]:
                problems.append(f"{tag}: HiGHS hit the time limit on {row['cls']}")
            elif row["status"] != "optimal":
                problems.append(f"{tag}: HiGHS status {row['status']} on {row['cls']}")
            if not row["err"] and not row["sound"]:
                problems.append(f"{tag}: HiGHS bound below the exact value on {row['cls']}")
    print("== problems ==")
    print("\n".join("  " + p for p in problems) if problems else "  none")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
