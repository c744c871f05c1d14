"""Benchmark: issue 25's "at the floor" table, every column measured side by side in one run.

For each student (the two peer highway students on 24 synthetic pose pairs when
../shared/peer-checkpoints is present; the arterial study's two students on ``--arterial-poses``
of its own captures), per condition:

* ``infer32``: the fastest float32 forward pass of the network over the P x 17 piece ends
  (images made beforehand; flush-to-zero on, oneDNN on and off, the faster taken): the floor;
* ``crown``, ``fast``: sensopt's 16-piece bounds (``bound_family``), float64, margin included;
* ``exact``: ``certify_case`` closed to 0.1% of tol on circle, square and triangle, from the
  same 16 pieces (crown), and its ratio to ``crown``;
* ``lirpa``: auto_LiRPA's CROWN at its best (float32, flush-to-zero, oneDNN, one batch of 16
  pieces per pose, on the same simplified network), when it is installed, with how many of
  our pieces are looser than its (by more than 1e-12; ours carry the float64 margin, its
  none).

Every time is the median of ``--repeat`` runs, the methods interleaved run by run.
Usage: python bench/bench_floor.py [--repeat 3] [--peer-poses 24] [--arterial-poses 132]
       [--conditions fog,night] [--no-arterial] [--no-exact] [--shared ../shared]
"""
from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.bounds.auto_lirpa import _Segment, torch_module, version
from sensopt.certification.branch import Budget
from sensopt.certification.case import certify_case
from sensopt.certification.options import CertifyOptions
from sensopt.certification.spec import CaseSpec
from sensopt.family import make_family
from sensopt.network import load_network
from sensopt.study.synthetic import SyntheticSpec, render, route_scenes
from sensopt.vehicle.inputs import linear_tolerance

PEERS = [("S_clear_84x28.pth", "s_clear_84x28", "S_clear"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28", "S_mixed")]


def median_times(runs: dict, repeat: int):
    """Median wall time and last result of every run, interleaved repeat by repeat."""
    times = {k: [] for k in runs}
    out = {}
    for _ in range(repeat):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            out[name] = fn()
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}, out


def end_images(fam):
    s = np.linspace(0.0, 1.0, 17)
    x = fam.clear[:, None] + torch.as_tensor(s)[None, :, None, None, None] * fam.delta[:, None]
    return x.reshape((-1,) + tuple(fam.clear.shape[1:])).float()


def infer32(prep, images):
    """The search network (simplified, float32) over the images, oneDNN on or off."""
    def run(mkldnn):
        def fn():
            with torch.backends.mkldnn.flags(enabled=mkldnn), torch.no_grad():
                return prep.search.forward(images)
        return fn
    return run(True), run(False)


class Lirpa:
    """auto_LiRPA's CROWN in float32 on s -> net(clear_p + s delta_p), 16 pieces per call."""

    def __init__(self, prep, fam):
        import auto_LiRPA

        self.lirpa = auto_LiRPA
        net = prep.simplified.to(dtype=torch.float32)
        self.wrapper = _Segment(torch_module(net), net.input_shape, net.device, torch.float32)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model = auto_LiRPA.BoundedModule(self.wrapper, torch.zeros(1, 1), verbose=0)
        params = {getattr(n, "ori_name", None): n for n in self.model.nodes() if type(n).__name__ == "BoundParams"}
        self.w, self.b = params["segment.weight"].param, params["segment.bias"].param
        self.clear, self.delta = fam.clear.float(), fam.delta.float()
        e = torch.linspace(0, 1, 17)
        self.lo, self.hi = e[:-1, None], e[1:, None]

    def __call__(self):
        los, his = [], []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for p in range(self.clear.shape[0]):
                with torch.no_grad():
                    self.w.copy_(self.delta[p].reshape(-1, 1))
                    self.b.copy_(self.clear[p].reshape(-1))
                x = self.lirpa.BoundedTensor((self.lo + self.hi) / 2, self.lirpa.PerturbationLpNorm(
                    norm=np.inf, x_L=self.lo, x_U=self.hi))
                lb, ub = self.model.compute_bounds(x=(x,), method="CROWN")
                los.append(lb.detach()[:, 0].double().numpy())
                his.append(ub.detach()[:, 0].double().numpy())
        return np.stack(los), np.stack(his)


def measure(label, net, fams, args, tol, rows):
    prep = PreparedNetwork.of(net)
    warm = make_family(fams[0][1].clear[:2].numpy(), fams[0][1].cond[:2].numpy(), "warm-up")
    bound_family(net, warm, 2, "crown", prepared=prep)
    for cname, fam in fams:
        images = end_images(fam)
        on, off = infer32(prep, images)
        runs = {"infer32_onednn": on, "infer32_native": off,
                "crown": lambda: bound_family(net, fam, 16, "crown", prepared=prep),
                "fast": lambda: bound_family(net, fam, 16, "fast", prepared=prep)}
        lirpa = None
        if version() is not None and args.lirpa and label.startswith("S_"):
            lirpa = Lirpa(prep, fam)
            lirpa()  # first-call costs, not timed
            runs["lirpa"] = lirpa
        if not args.no_exact:
            spec = CaseSpec.of(CertifyOptions(pieces=16, method="crown", profiles="circle,square,triangle"),
                               fam.P, tol=tol, window=None, budget=Budget(gap=1e-3 * tol, time_limit=600))
            runs["exact"] = lambda: certify_case(net, fam, spec, prepared=prep)
        t, out = median_times(runs, args.repeat)
        floor = min(t["infer32_onednn"], t["infer32_native"])
        row = {"student": label, "cond": cname, "P": fam.P, "infer32": floor, "crown": t["crown"],
               "fast": t["fast"], "crown/inf": t["crown"] / floor, "fast/inf": t["fast"] / floor}
        if "exact" in t:
            row.update(exact=t["exact"], **{"exact/crown": t["exact"] / t["crown"]},
                       pieces=out["exact"].pieces.N)
        if lirpa is not None:
            lo, hi = out["lirpa"]
            pb = out["crown"]
            looser = int(np.sum((pb.lo < lo - 1e-12) | (pb.hi > hi + 1e-12)))
            row.update(lirpa=t["lirpa"], **{"lirpa/crown": t["lirpa"] / t["crown"],
                                            "lirpa/fast": t["lirpa"] / t["fast"]},
                       looser=looser, of=int(pb.lo.size),
                       worse_by=float(np.max(np.maximum(pb.hi - hi, lo - pb.lo))))
        rows.append(row)
        print("  " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()),
              flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--peer-poses", type=int, default=24)
    ap.add_argument("--arterial-poses", type=int, default=132)
    ap.add_argument("--conditions", default="fog,night")
    ap.add_argument("--no-arterial", action="store_true")
    ap.add_argument("--no-exact", action="store_true")
    ap.add_argument("--no-lirpa", dest="lirpa", action="store_false")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    tol = linear_tolerance()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, auto_LiRPA {version() or 'absent'}, "
          f"tol {tol:.6f}, medians of {args.repeat}", flush=True)
    rows = []
    folder = Path(args.shared) / "peer-checkpoints"
    spec = SyntheticSpec(poses=args.peer_poses)
    scene = route_scenes(args.peer_poses, np.random.default_rng(7))
    clear = render(scene, spec, "clear")
    peer_fams = [(c, make_family(clear, render(scene, spec, c), c)) for c in conds]
    for fname, arch, label in PEERS:
        if (folder / fname).exists():
            measure(label, load_network(folder / fname, arch), peer_fams, args, tol, rows)
        else:
            print(f"{fname} absent: skipped")
    if not args.no_arterial:
        from sensopt.study.studies import build_study, load_study

        built = build_study(load_study("arterial"))
        caps = built.captures()
        take = np.arange(min(args.arterial_poses, caps.P))
        fams = [(c, make_family(np.asarray(caps.clear)[take], np.asarray(caps.conditions[c])[take], c))
                for c in conds if c in caps.condition_names]
        for student, _, _ in built.students:
            measure(f"arterial {student}", built.network(student), fams, args, tol, rows)
    print()
    cols = ["student", "cond", "P", "infer32", "crown", "fast", "crown/inf", "fast/inf", "exact",
            "exact/crown", "lirpa", "lirpa/crown", "lirpa/fast", "looser"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r[c]:.3g}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in cols))


if __name__ == "__main__":
    main()
