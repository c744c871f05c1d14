"""Benchmark: CPU and GPU side by side in one run (issue 25, item 5).

For each peer student (../shared/peer-checkpoints, skipped when absent) on deterministic
synthetic crops (``--poses`` poses, fog and night), and with ``--study arterial`` also a
shipped world study's students on their own captures (built or taken from the study cache):

* the 16-piece bounds with ``crown`` (the default) and ``fast`` (best of ``--repeat``);
* ``certify_case`` with the criterion closed to a gap of 0.1% tol (circle, square,
  triangle; branch and bound, the witness replays; one run);

each on the CPU and on CUDA, after one untimed warm-up call per device (CUDA's context and
kernels), with the ratio CPU / GPU, and whether the two devices' 16-piece bounds agree
within their margins and the cases' verdicts are the same. Without a CUDA device the CPU
column is measured and the GPU column says it was not (the run still ends normally).

Usage: python bench/bench_device.py [--poses 24] [--repeat 2] [--threads N] [--shared ../shared]
       [--study arterial] [--no-certify]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.certification.branch import Budget
from sensopt.certification.case import certify_case
from sensopt.certification.options import CertifyOptions
from sensopt.certification.spec import CaseSpec
from sensopt.family import make_family
from sensopt.network import load_network
from sensopt.study.synthetic import SyntheticSpec, render, route_scenes
from sensopt.vehicle.inputs import linear_tolerance

NETS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]
MEASURES = ("crown", "fast", "certify")


def peer_data(args):
    spec = SyntheticSpec(poses=args.poses)
    scene = route_scenes(args.poses, np.random.default_rng(7))
    clear = render(scene, spec, "clear")
    return [(f"syn {c}", clear, render(scene, spec, c)) for c in ("fog", "night")]


def networks(args):
    """(name, network, [(label, clear, cond)])."""
    folder = Path(args.shared) / "peer-checkpoints"
    for fname, arch in NETS:
        if (folder / fname).exists():
            yield arch, load_network(folder / fname, arch), peer_data(args)
        else:
            print(f"{fname} absent: skipped")
    if args.study:
        from sensopt.study.studies import build_study, load_study

        built = build_study(load_study(args.study))
        caps = built.captures()
        take = np.linspace(0, caps.P - 1, min(args.poses, caps.P)).round().astype(int)
        data = [(f"{args.study[:4]} {c}", *(a[take] for a in caps.segment(c))) for c in caps.condition_names]
        for student, _, arch in built.students:
            yield f"{args.study[:4]} {student}", built.network(student), data


def best(fn, repeat: int):
    t, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
    return t, out


def measure(net, clear, cond, label, dev: str, args, spec):
    """Seconds of each measure on ``dev`` and what they computed."""
    d_net = net.to(device=dev)
    prep = PreparedNetwork.of(d_net)
    fam = make_family(clear, cond, label, device=dev)
    bound_family(d_net, fam, 16, "fast", prepared=prep)  # the warm-up, untimed
    times, outs = {}, {}
    for method in ("crown", "fast"):
        times[method], outs[method] = best(lambda m=method: bound_family(d_net, fam, 16, m, prepared=prep),
                                           args.repeat)
    if spec is not None:
        times["certify"], outs["certify"] = best(lambda: certify_case(d_net, fam, spec, prepared=prep), 1)
    return times, outs


def agree(cpu, gpu) -> str:
    """yes when both devices' bounds lie within each other's margins (and the verdicts match)."""
    ok = True
    for m in ("crown", "fast"):
        tol = cpu[m].margin + gpu[m].margin
        ok &= bool(np.abs(cpu[m].lo - gpu[m].lo).max() <= tol and np.abs(cpu[m].hi - gpu[m].hi).max() <= tol)
    if "certify" in cpu:
        ok &= all(cpu["certify"].outcomes[k].verdict == gpu["certify"].outcomes[k].verdict
                  for k in cpu["certify"].outcomes)
    return "yes" if ok else "NO"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's)")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--study", help="a shipped world study (e.g. arterial): its students too")
    ap.add_argument("--no-certify", action="store_true", help="the bounds only")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    gpu = torch.cuda.is_available()
    name = torch.cuda.get_device_name(0) if gpu else "none"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, GPU: {name}; float64, "
          f"16 pieces, bounds best of {args.repeat}, certify_case (gap 1e-3 tol) one run")
    tol = linear_tolerance()
    opts = CertifyOptions(pieces=16, profiles="circle,square,triangle")
    print(f"{'network':16s} {'data':10s} {'P':>3s} {'measure':8s} {'cpu s':>8s} {'gpu s':>8s} {'cpu/gpu':>8s}  agree")
    for arch, net, data in networks(args):
        for label, clear, cond in data:
            spec = None if args.no_certify else CaseSpec.of(
                opts, clear.shape[0], tol=tol, window=None, budget=Budget(gap=1e-3 * tol, time_limit=600))
            t_cpu, o_cpu = measure(net, clear, cond, label, "cpu", args, spec)
            t_gpu, o_gpu = measure(net, clear, cond, label, "cuda", args, spec) if gpu else (None, None)
            same = agree(o_cpu, o_gpu) if gpu else "-"
            for m in MEASURES:
                if m not in t_cpu:
                    continue
                g = f"{t_gpu[m]:8.2f} {t_cpu[m] / t_gpu[m]:8.1f}" if gpu else f"{'-':>8s} {'-':>8s}"
                print(f"{arch:16s} {label:10s} {clear.shape[0]:3d} {m:8s} {t_cpu[m]:8.2f} {g}  {same}", flush=True)
    if not gpu:
        print("no CUDA device here: the GPU column was not measured")


if __name__ == "__main__":
    main()
