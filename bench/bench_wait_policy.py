"""Benchmark: OpenMP's wait policy with a busy process beside the bounds (issue 25, item 3).

The 16-piece crown bounds of the peer student S_mixed (../shared/peer-checkpoints) on
deterministic synthetic crops (fog, ``--poses`` poses), with 2 torch threads, while another
process spins on a core (``python -c "while True: pass"``, started before and killed after
each run), under ``OMP_WAIT_POLICY=ACTIVE`` and ``PASSIVE``. The policy is read when torch's
OpenMP runtime loads, so every run is a fresh process; the runs interleave the two
policies, and the table gives each one's median of ``--repeat`` runs and their ratio.
Only the bound_family call is timed (loading and preparing the network are not).

Usage: python bench/bench_wait_policy.py [--poses 6] [--repeat 3] [--threads 2] [--shared ../shared]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

POLICIES = ("ACTIVE", "PASSIVE")
NET = ("S_mixed_84x28_w3.pth", "s_mixed_84x28")


def child(args) -> None:
    """One run, in this (fresh) process: print the seconds of the bounds."""
    import time

    import numpy as np
    import torch

    from sensopt.bounds import PreparedNetwork, bound_family
    from sensopt.family import make_family
    from sensopt.network import load_network
    from sensopt.study.synthetic import SyntheticSpec, render, route_scenes

    torch.set_num_threads(args.threads)
    net = load_network(Path(args.shared) / "peer-checkpoints" / NET[0], NET[1])
    spec = SyntheticSpec(poses=args.poses)
    scene = route_scenes(args.poses, np.random.default_rng(7))
    fam = make_family(render(scene, spec, "clear"), render(scene, spec, "fog"), "fog")
    prep = PreparedNetwork.of(net)
    t0 = time.perf_counter()
    bound_family(net, fam, 16, "crown", prepared=prep)
    print(f"{time.perf_counter() - t0:.4f}")


def one(args, policy: str) -> float:
    env = {**os.environ, "OMP_WAIT_POLICY": policy, "OMP_NUM_THREADS": str(args.threads)}
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        p = subprocess.run([sys.executable, __file__, "--child", "--poses", str(args.poses),
                            "--threads", str(args.threads), "--shared", args.shared],
                           env=env, capture_output=True, text=True, timeout=300)
    finally:
        busy.kill()
        busy.wait()
    if p.returncode:
        raise SystemExit(f"run with OMP_WAIT_POLICY={policy} failed:\n{p.stderr}")
    return float(p.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=6, help="synthetic poses (fog)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the bounding process")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    if not (Path(args.shared) / "peer-checkpoints" / NET[0]).exists():
        print(f"{NET[0]} absent under {args.shared}/peer-checkpoints: nothing to measure")
        return
    times = {p: [] for p in POLICIES}
    for _ in range(args.repeat):  # interleaved, so a busy spell does not land on one policy only
        for policy in POLICIES:
            times[policy].append(one(args, policy))
    med = {p: statistics.median(v) for p, v in times.items()}
    print(f"S_mixed 84x28, {args.poses} poses x 16 pieces, crown, {args.threads} torch threads, "
          f"one spinning process beside it; {os.cpu_count()} cores; median of {args.repeat}")
    print(f"{'policy':8s} {'median s':>9s}  runs")
    for p in POLICIES:
        print(f"{p:8s} {med[p]:9.2f}  " + " ".join(f"{t:.2f}" for t in times[p]))
    print(f"ACTIVE / PASSIVE: {med['ACTIVE'] / med['PASSIVE']:.1f}x")


if __name__ == "__main__":
    main()
