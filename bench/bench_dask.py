"""Benchmark: a multi-model study on a dask.distributed cluster, 2 workers against 1, side by
side in one run, and the in-process run they must equal bit for bit.

The models: the shipped highway study's clear-trained student (s_clear_84x28) and
``--models - 1`` copies of it with every weight scaled by (1 + 0.01 N(0, 1)) (deterministic
seeds): a stand-in for a seed sweep, networks of one architecture and similar weights. The
captures: the highway study's, every ``--stride``-th pose, conditions fog, night, low_sun.

Printed, wall clock (time.perf_counter), one run each:

* in process (one thread: ``torch.set_num_threads(1)``, as every worker), the reference;
* ``--scheduler local --workers 1`` and ``--workers 2`` (or any ``--workers`` list): the
  cluster's start and close (``dask_client`` alone) and the whole certify_models call,
  which includes them; the ratio of the 1-worker run to each;
* whether every record equals the in-process one apart from timing and how fields;
* per-case seconds (case timings summed) and an estimate of a 16-model sweep: per-model
  seconds x 16 / workers + the measured start (assumes the cases spread evenly, workers
  as fast as these, networks of this size).

On a shared machine the numbers move with the other load; run it on quiet cores for
figures to quote. Usage: python bench/bench_dask.py [--models 4] [--stride 4]
[--pieces 16] [--workers 1,2] [--scheduler ADDRESS]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from sensopt.results.records import findings


def models(n: int):
    import sensopt
    from sensopt.network import Conv2d, Linear, Network

    base = sensopt.build_study(sensopt.load_study("highway")).network("clear-trained")
    out = [Network(base.layers, base.input_shape, "seed0")]
    for seed in range(1, n):
        gen = torch.Generator().manual_seed(seed)
        layers = []
        for layer in base.layers:
            if isinstance(layer, (Conv2d, Linear)):
                scale = lambda t: t * (1 + 0.01 * torch.randn(t.shape, generator=gen, dtype=t.dtype))  # noqa: E731
                layer = (Conv2d(scale(layer.weight), scale(layer.bias), layer.stride, layer.padding)
                         if isinstance(layer, Conv2d) else Linear(scale(layer.weight), scale(layer.bias)))
            layers.append(layer)
        out.append(Network(tuple(layers), base.input_shape, f"seed{seed}"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=int, default=4)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--pieces", type=int, default=16)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--scheduler", help="a running cluster's address instead of local clusters")
    a = ap.parse_args()

    import sensopt
    from sensopt.certification.run import certify_models
    from sensopt.certification.cluster import dask_client

    caps = sensopt.build_study(sensopt.load_study("highway")).captures()
    nets = models(a.models)
    conditions = ["fog", "night", "low_sun"]
    opts = sensopt.CertifyOptions(pieces=a.pieces, stride=a.stride)
    jobs = [(n, None) for n in nets]
    print(f"{a.models} models x {len(conditions)} conditions, {caps.P // a.stride} poses, "
          f"{a.pieces} pieces; torch {torch.__version__}")

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ref = certify_models(jobs, caps, opts, conditions=conditions)
    t_ref = time.perf_counter() - t0
    case_s = [sum(c["timings"][k] for k in ("bounds_s", "witness_s", "refine_s")) for c in ref["cases"]]
    print(f"in process, 1 thread: {t_ref:.2f} s ({np.mean(case_s):.2f} s a case, "
          f"{sum(case_s) / a.models:.2f} s a model)")

    runs = {}
    for w in ([None] if a.scheduler else [int(x) for x in a.workers.split(",")]):
        start = 0.0
        if a.scheduler is None:
            t0 = time.perf_counter()
            with dask_client("local", w):
                pass
            start = time.perf_counter() - t0
        o = opts.replace(scheduler=a.scheduler or "local", workers=w or 1)
        t0 = time.perf_counter()
        res = certify_models(jobs, caps, o, conditions=conditions)
        wall = time.perf_counter() - t0
        same = json.dumps(findings(res)) == json.dumps(findings(ref))
        blocks = sorted({c["timings"].get("bounds_blocks", 0) for c in res["cases"]})
        runs[w] = wall
        inside = np.mean([sum(c["timings"][k] for k in ("bounds_s", "witness_s", "refine_s"))
                          for c in res["cases"]])
        print(f"dask {a.scheduler or 'local'} workers={w}: {wall:.2f} s (cluster start and close "
              f"{start:.2f} s; {inside:.2f} s a case inside a worker), pose blocks per case "
              f"{blocks}, bit-identical to in process: {same}")
        if w and a.scheduler is None:
            per_model = sum(case_s) / a.models
            print(f"  estimate, 16-model sweep on {w} such workers: 16 x {per_model:.2f} s / {w} "
                  f"+ {start:.1f} s = {16 * per_model / w + start:.1f} s")
    if 1 in runs:
        for w, t in runs.items():
            if w != 1:
                print(f"ratio 1 worker / {w} workers: {runs[1] / t:.2f}x")


if __name__ == "__main__":
    main()
